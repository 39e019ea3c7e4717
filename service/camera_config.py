"""Camera configuration and status: the body of ``PUT /api/v1/cameras/{id}`` and the Redis payloads.

The calibration is validated (and resolved) with `service.calibration_file.calibration_from_dict`;
whichever form the user gave, the stored config keeps the resolved vanishing-point form
``{vp1, vp2, pp, scale, focal}`` so that workers never redo the line fitting and every reader sees
the same numbers.  An impossible calibration is a validation error whose message is the reason.
"""

from __future__ import annotations

import importlib
import math
import re
import time
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.calibration import Calibration, CalibrationError
from service.calibration_file import calibration_from_dict

CAMERA_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
CAMERA_ID_HELP = "1-64 characters: letters, digits, '_', '.', '-' (starting with a letter or digit)"

Point = tuple[float, float]


def check_camera_id(cam_id: str) -> str:
    """Camera ids go into Redis keys inside a ``{cam:ID}`` hash tag, so braces and spaces are refused."""
    if not isinstance(cam_id, str) or not CAMERA_ID_RE.match(cam_id):
        raise ValueError(f"invalid camera id {cam_id!r}: expected {CAMERA_ID_HELP}")
    return cam_id


class Location(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lat: Annotated[float, Field(ge=-90, le=90)] | None = None
    lon: Annotated[float, Field(ge=-180, le=180)] | None = None
    road: str | None = Field(default=None, max_length=200)
    direction: str | None = Field(default=None, max_length=100)


def resolve_calibration(data: Any, image_size: tuple[int, int] | None = None) -> dict[str, Any]:
    """Either calibration form -> ``{vp1, vp2, pp, scale, focal}``; raises `CalibrationError` with the reason."""
    cal = calibration_from_dict(data, image_size)
    return cal.to_dict()


def _danger_config_model() -> type[BaseModel] | None:
    """``service.danger_config.DangerConfig`` when that module exists (it is optional here)."""
    try:
        mod = importlib.import_module("service.danger_config")
    except ImportError:
        return None
    model = getattr(mod, "DangerConfig", None)
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


class CameraConfig(BaseModel):
    """One camera, as integrations PUT it and workers read it."""

    model_config = ConfigDict(extra="forbid")

    source: str = Field(min_length=1, max_length=2000, description="file path, rtsp:// or http(s):// URL")
    name: str = Field(default="", max_length=200)
    location: Location = Field(default_factory=Location)
    calibration: dict[str, Any] | None = Field(
        default=None,
        description="either form ({vp1, vp2, pp, scale} or {lines_u, lines_v, reference, image_size}); "
        "stored resolved as {vp1, vp2, pp, scale, focal}",
    )
    roi: list[Point] | None = Field(default=None, description="road region: polygon of image points [[x, y], ...]")
    speed_limit_kmh: Annotated[float, Field(gt=0, le=500)] | None = None
    thresholds: dict[str, Any] = Field(default_factory=dict, description="danger thresholds (service.danger_config)")

    @field_validator("calibration")
    @classmethod
    def _calibration(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        if v is None:
            return None
        try:
            return resolve_calibration(v)
        except CalibrationError as err:
            raise ValueError(f"impossible calibration: {err}") from None

    @field_validator("roi")
    @classmethod
    def _roi(cls, v: list[Point] | None) -> list[Point] | None:
        if v is None:
            return None
        if len(v) < 3:
            raise ValueError(f"roi needs at least 3 image points [x, y], got {len(v)}")
        arr = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(arr)):
            raise ValueError("roi points must be finite numbers")
        # Shoelace area: a degenerate polygon (all points on a line) selects nothing.
        x, y = arr[:, 0], arr[:, 1]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        if area < 1.0:
            raise ValueError("roi polygon has (almost) zero area; expected a region of the image")
        return v

    @field_validator("thresholds")
    @classmethod
    def _thresholds(cls, v: dict[str, Any]) -> dict[str, Any]:
        model = _danger_config_model()
        if model is not None:
            # Validate and keep only what the user gave (defaults stay the danger module's business).
            model.model_validate(v)
            return v
        bad = {k: val for k, val in v.items() if not isinstance(val, int | float) or isinstance(val, bool)}
        if bad:
            raise ValueError(f"thresholds must map names to numbers; not numbers: {sorted(bad)}")
        if not all(math.isfinite(float(val)) for val in v.values()):
            raise ValueError("thresholds must be finite numbers")
        return v

    def calibration_obj(self) -> Calibration | None:
        """The `Calibration` for workers (None when the camera has none yet)."""
        return None if self.calibration is None else calibration_from_dict(self.calibration)


class CameraStatus(BaseModel):
    """What a worker reports about a camera (``put_status``); ``online`` is re-judged on read by age."""

    model_config = ConfigDict(extra="forbid")

    online: bool = False
    fps: float = 0.0
    frames: int = 0
    dropped_frames: int = 0
    last_frame_at: float | None = Field(default=None, description="unix time of the last frame's capture")
    frame_age_ms: float | None = Field(default=None, description="capture-to-publish latency of the last frame")
    worker: str | None = None
    error: str | None = None
    updated_at: float = Field(default_factory=time.time)
