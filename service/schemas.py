"""Boundary payloads (files, Redis, API): the per-frame vehicle state and the alert.

These are the stable shapes of ``states.jsonl`` / ``alerts.jsonl`` (issue 3) and of the
Redis streams and the API (issue 4).  Inside the pipeline plain dataclasses and numpy
arrays are used; these models are built only at the edges.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

XY = tuple[float, float]

AlertType = Literal[
    "close_following",
    "conflict",
    "crash_predicted",
    "crash_detected",
    "stopped_vehicle",
    "speeding",
]
ALERT_TYPES: tuple[str, ...] = get_args(AlertType)


class VehicleState(BaseModel):
    id: int
    cls: str = Field(alias="class")
    x_m: float
    y_m: float
    speed_kmh: float
    footprint_m: list[XY] = Field(min_length=4, max_length=4)
    image_box: tuple[float, float, float, float]
    pred: dict[str, XY] = Field(default_factory=dict, description="horizon in seconds -> predicted [x, y] m")
    heading_deg: float | None = None
    accel_mps2: float | None = None
    speed_settled: bool | None = Field(
        default=None,
        description="False while the track has had fewer than six fixes on its course: speed, heading and"
        " predictions are then the filter's first guesses (off by tens of km/h), not measurements",
    )

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class FrameState(BaseModel):
    """One line of states.jsonl; one entry of a camera's state stream."""

    model_config = ConfigDict(extra="forbid")

    frame: int
    t: float
    vehicles: list[VehicleState] = Field(default_factory=list)
    camera: str | None = None
    captured_at: float | None = Field(default=None, description="unix time the frame was captured")
    danger_max: float | None = Field(default=None, description="highest danger-map value over the horizons")


class Alert(BaseModel):
    """One line of alerts.jsonl; one entry of the alert stream."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(description="stable incident id: the same incident updates, it is not repeated")
    type: AlertType
    frame: int
    t: float
    vehicles: list[int]
    location_m: XY
    severity: float = Field(ge=0.0, le=1.0)
    measures: dict[str, float | None] = Field(default_factory=dict)
    location_px: XY | None = None
    update: int = Field(default=0, description="0 for a new incident, then 1, 2, ... for its updates")
    camera: str | None = None
    camera_name: str | None = None
    camera_location: dict | None = None
    snapshot_key: str | None = None
