"""Ground truth of a rendered scene (`truth.json`), as pydantic models.

Every position is in **crashcast's road frame** (metres): origin on the road below the
camera, ``x`` along the road direction that points away from the camera (the one whose
camera-frame z component is positive, `Calibration.e_u`), ``y`` along the horizontal
perpendicular with positive camera-frame z (`Calibration.e_v`).  These are exactly the
coordinates that `service.geometry.image_to_road` returns with the scene's exact
calibration, so truth and measurements compare directly.  ``heading`` is the direction of
travel in that frame, degrees, ``atan2(dy, dx)``.

Per-vehicle series are columnar: entry ``k`` of every list belongs to ``frame[k]``.  A
vehicle has an entry in every frame in which part of its silhouette lies inside the
image (even when hidden behind another vehicle: see ``visible_frac``).

* ``footprint_m``: the box's bottom face, 4 x [x, y], corners 0 front-left, 1 front-right,
  2 rear-right, 3 rear-left (the driver's left and right in the world);
* ``box3d_px``: the 8 box corners in pixels, bottom face 0-3 (as the footprint) then the
  roof 4-7, corner 4 above corner 0; null while a corner is behind the camera;
* ``image_box``: [x1, y1, x2, y2], the box's silhouette clipped to the frame;
* ``visible_frac``: the part of the silhouette that is inside the frame and not covered
  by nearer vehicles; ``fully_visible``: the whole silhouette is inside the frame and
  nothing covers it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

XY = tuple[float, float]

ROAD_FRAME_DOC = (
    "crashcast road frame: origin on the road below the camera; x = road direction with positive "
    "camera-frame z (Calibration.e_u); y = horizontal perpendicular with positive camera-frame z "
    "(Calibration.e_v); metres; equals service.geometry.image_to_road with the exact calibration"
)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class CameraTruth(_Model):
    height_m: float
    pitch_deg: float
    yaw_deg: float
    roll_deg: float
    fov_deg: float
    width: int
    height: int
    pp: XY
    focal_px: float
    road_signs: XY = Field(description="(sx, sy): road frame x = sx * world X, y = sy * world Y")


class LaneTruth(_Model):
    id: int
    index: int = Field(description="0 = the outer (slow) lane of its direction")
    centre_y_m: float
    width_m: float
    direction: Literal[1, -1] = Field(description="+1: traffic towards +x of the road frame (going away)")


class VehicleTruth(_Model):
    id: int
    cls: Literal["car", "truck"] = Field(alias="class", description="what a COCO detector would call it")
    kind: Literal["car", "van", "truck"]
    length_m: float
    width_m: float
    height_m: float
    colour_bgr: tuple[float, float, float]
    frame: list[int] = Field(default_factory=list)
    t: list[float] = Field(default_factory=list)
    x_m: list[float] = Field(default_factory=list)
    y_m: list[float] = Field(default_factory=list)
    speed_kmh: list[float] = Field(default_factory=list)
    heading: list[float] = Field(default_factory=list, description="degrees in the road frame")
    lane: list[int] = Field(default_factory=list, description="lane id nearest to the footprint centre")
    footprint_m: list[list[XY]] = Field(default_factory=list)
    image_box: list[tuple[float, float, float, float]] = Field(default_factory=list)
    box3d_px: list[list[XY] | None] = Field(default_factory=list)
    visible_frac: list[float] = Field(default_factory=list)
    fully_visible: list[bool] = Field(default_factory=list)

    def index_of(self, frame: int) -> int | None:
        try:
            return self.frame.index(frame)
        except ValueError:
            return None


class CollisionTruth(_Model):
    t: float = Field(description="the instant the footprints first touch, seconds")
    frame: int = Field(description="the first frame at or after the contact")
    vehicles: tuple[int, int]
    type: Literal["rear_end", "sideswipe"]
    location_m: XY
    footprints_m: tuple[list[XY], list[XY]] = Field(description="both footprints at the contact instant")
    speeds_kmh: XY = Field(description="both speeds just before the contact")


class StoppedTruth(_Model):
    id: int
    t_stop: float
    location_m: XY
    reason: Literal["breakdown", "crash"]


class SceneTruth(_Model):
    scene: str
    seed: int
    fps: float
    n_frames: int
    duration_s: float
    image_size: tuple[int, int]
    camera: CameraTruth
    road_frame: str = ROAD_FRAME_DOC
    lanes: list[LaneTruth]
    speed_limit_kmh: float
    vehicles: list[VehicleTruth]
    collisions: list[CollisionTruth] = Field(default_factory=list)
    stopped: list[StoppedTruth] = Field(default_factory=list)

    def vehicle(self, vid: int) -> VehicleTruth:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(f"no vehicle {vid} in the truth of scene {self.scene!r}")


def save_truth(truth: SceneTruth, path: str | Path) -> None:
    Path(path).write_text(json.dumps(truth.model_dump(by_alias=True), separators=(",", ":")))


def load_truth(path: str | Path) -> SceneTruth:
    """Read ``truth.json`` from a scene directory (or the file itself)."""
    p = Path(path)
    if p.is_dir():
        p = p / "truth.json"
    try:
        text = p.read_text()
    except OSError as err:
        raise ValueError(f"cannot read scene truth {p}: {err.strerror}; expected a `crashcast synth` output") from None
    return SceneTruth.model_validate_json(text)
