"""BrnoCompSpeed files: the ground truth (``gt_data.pkl``) and system results (JSON).

Both are read into plain dataclasses.  The ground truth is a Python-2 pickle holding
numpy arrays; it is read with an unpickler that only admits the handful of numpy and
builtin constructors those files use, so a hostile ``.pkl`` cannot run code.

The result format is BrnoCompSpeed's (``SOURCES.md``)::

    {"camera_calibration": {"vp1": [x, y], "vp2": [x, y], "pp": [x, y], "scale": s},
     "cars": [{"id": int, "frames": [int, ...], "posX": [...], "posY": [...]}, ...]}

crashcast's ``system.json`` adds ``speed_kmh`` per car (one number, or one number per
frame); it is accepted as it is.  Other extra keys (``contours`` ...) are ignored.
"""

from __future__ import annotations

import codecs
import json
import math
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from service.calibration import Calibration, CalibrationError

IMAGE_SIZE = (1920, 1080)  # every BrnoCompSpeed recording


class BrnoFormatError(ValueError):
    """A BrnoCompSpeed file that is missing or not in the expected shape."""


# ----------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class DistanceMeasurement:
    """A segment on the road whose length was measured on site."""

    p1: np.ndarray  # (2,) image point
    p2: np.ndarray  # (2,) image point
    distance_m: float
    to_vp1: bool  # True: runs along the traffic (towards vp1)


@dataclass(frozen=True)
class GroundTruthCar:
    """One lidar-measured vehicle."""

    car_id: int
    speed_kmh: float
    valid: bool  # only valid cars are scored
    lanes: frozenset[int]
    crossing_lines: np.ndarray  # (K,) measurement-line ids, in file order (last-listed line ... line 0)
    crossing_times: np.ndarray  # (K,) video time in seconds of each crossing
    time_last_shifted: float
    acceleration: float | None  # sessions 1 to 6 only

    @property
    def time_last(self) -> float:
        """The time the evaluation matches on: the file's last-listed crossing (line 0)."""
        return float(self.crossing_times[-1])


@dataclass(frozen=True)
class GroundTruth:
    """The contents of one recording's ``gt_data.pkl``."""

    fps: float
    measurement_lines: np.ndarray  # (M,3) image lines a*x + b*y + c = 0
    lane_div_lines: np.ndarray  # (L,3); consecutive pairs bound lane 0, 1, ...
    invalid_lanes: frozenset[int]
    distances: tuple[DistanceMeasurement, ...]
    cars: tuple[GroundTruthCar, ...]
    source: str = ""

    @property
    def distance_pairs(self) -> np.ndarray:
        """(K,4) ``[x1, y1, x2, y2]`` of every measured segment."""
        if not self.distances:
            return np.empty((0, 4))
        return np.array([np.concatenate([d.p1, d.p2]) for d in self.distances])

    @property
    def distance_m(self) -> np.ndarray:
        return np.array([d.distance_m for d in self.distances], dtype=np.float64)

    @property
    def to_vp1(self) -> np.ndarray:
        return np.array([d.to_vp1 for d in self.distances], dtype=bool)


def _numpy_global(module: str, name: str) -> Any:
    # numpy 2 moved numpy.core to numpy._core; the Python-2 pickles name the old path,
    # pickles written by numpy 2 the new one.
    if module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        try:
            from numpy._core import multiarray
        except ImportError:  # numpy < 2
            from numpy.core import multiarray  # type: ignore[no-redef]
        return getattr(multiarray, name)
    return getattr(np, name)


_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}
_ALLOWED_BUILTINS = {"set": set, "frozenset": frozenset, "list": list, "dict": dict, "tuple": tuple}


class _GroundTruthUnpickler(pickle.Unpickler):
    """Admits only numpy arrays/scalars and builtin containers: a pickle cannot run code."""

    def find_class(self, module: str, name: str) -> Any:
        if module in ("__builtin__", "builtins") and name in _ALLOWED_BUILTINS:
            return _ALLOWED_BUILTINS[name]
        if (module, name) == ("_codecs", "encode"):  # how Python 3 writes bytes at protocol 2
            return codecs.encode
        if (module, name) in _ALLOWED_GLOBALS:
            return _numpy_global(module, name)
        raise pickle.UnpicklingError(
            f"gt_data.pkl refers to {module}.{name}; a BrnoCompSpeed ground truth holds only "
            "numpy arrays, numbers, lists, dicts and sets"
        )


def _line_array(value: Any, field: str, path: str) -> np.ndarray:
    try:
        arr = np.array([np.asarray(v, dtype=np.float64).reshape(3) for v in value]).reshape(-1, 3)
    except (TypeError, ValueError) as err:
        raise BrnoFormatError(f"{path}: '{field}' must be a list of (3,) image lines (a, b, c); {err}") from err
    if not np.all(np.isfinite(arr)):
        raise BrnoFormatError(f"{path}: '{field}' contains NaN or infinite values")
    return arr


def _point2(value: Any, what: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64).reshape(-1)
    if p.size == 3:
        p = p[:2] / p[2]
    if p.size != 2 or not np.all(np.isfinite(p)):
        raise ValueError(f"{what} must be an image point (x, y) or homogeneous (x, y, 1)")
    return p


def ground_truth_from_dict(raw: Any, source: str = "gt_data") -> GroundTruth:
    """Typed ground truth from the dict stored in ``gt_data.pkl``."""
    if not isinstance(raw, dict):
        raise BrnoFormatError(f"{source}: expected a dict with fps, measurementLines, ..., got {type(raw).__name__}")
    required = ("fps", "measurementLines", "laneDivLines", "cars")
    missing = [k for k in required if k not in raw]
    if missing:
        raise BrnoFormatError(f"{source}: missing key(s) {missing}; expected {list(required)} (+ distanceMeasurement)")
    fps = float(raw["fps"])
    if not (math.isfinite(fps) and fps > 0):
        raise BrnoFormatError(f"{source}: fps must be a positive number, got {raw['fps']!r}")
    lines = _line_array(raw["measurementLines"], "measurementLines", source)
    lanes = _line_array(raw["laneDivLines"], "laneDivLines", source)
    if len(lines) < 1:
        raise BrnoFormatError(f"{source}: no measurementLines; at least one is needed")
    if len(lanes) < 2:
        raise BrnoFormatError(f"{source}: {len(lanes)} laneDivLines; at least two are needed to bound a lane")
    distances = []
    for i, d in enumerate(raw.get("distanceMeasurement", [])):
        try:
            distances.append(
                DistanceMeasurement(
                    _point2(d["p1"], "p1"), _point2(d["p2"], "p2"), float(d["distance"]), bool(d["toVP1"])
                )
            )
        except (KeyError, TypeError, ValueError) as err:
            raise BrnoFormatError(
                f"{source}: distanceMeasurement[{i}] must be {{p1, p2, distance, toVP1}}; {err!r}"
            ) from err
    cars = []
    for i, c in enumerate(raw["cars"]):
        try:
            inter = list(c["intersections"])
            if not inter:
                raise ValueError("no intersections")
            acc = c.get("acceleration")
            cars.append(
                GroundTruthCar(
                    car_id=int(c["carId"]),
                    speed_kmh=float(c["speed"]),
                    valid=bool(c["valid"]),
                    lanes=frozenset(int(v) for v in c["laneIndex"]),
                    crossing_lines=np.array([int(x["measurementLineId"]) for x in inter]),
                    crossing_times=np.array([float(x["videoTime"]) for x in inter]),
                    time_last_shifted=float(c.get("timeIntersectionLastShifted", math.nan)),
                    acceleration=None if acc is None else float(acc),
                )
            )
        except (KeyError, TypeError, ValueError) as err:
            raise BrnoFormatError(
                f"{source}: cars[{i}] must have carId, speed, valid, laneIndex (set) and "
                f"intersections [{{measurementLineId, videoTime}}, ...]; {err!r}"
            ) from err
    invalid = frozenset(int(v) for v in raw.get("invalidLanes", ()))
    return GroundTruth(fps, lines, lanes, invalid, tuple(distances), tuple(cars), source)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a BrnoCompSpeed ``gt_data.pkl`` (Python-2 pickle, protocol 2)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = _GroundTruthUnpickler(fh, encoding="latin1").load()
    except FileNotFoundError as err:
        raise BrnoFormatError(f"{p}: no such file; expected a BrnoCompSpeed gt_data.pkl") from err
    except OSError as err:
        raise BrnoFormatError(f"{p}: cannot read ({err.strerror})") from err
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError) as err:
        raise BrnoFormatError(f"{p}: not a BrnoCompSpeed gt_data.pkl pickle ({err})") from err
    return ground_truth_from_dict(raw, str(p))


# ----------------------------------------------------------------------------- system results


@dataclass(frozen=True)
class ResultCar:
    """One tracked vehicle of a system result."""

    car_id: int
    frames: np.ndarray  # (N,) frame numbers (time = frame / fps)
    pos: np.ndarray  # (N,2) image point on the road plane, 1920x1080 pixels
    speed_kmh: np.ndarray | None = None  # crashcast: (1,) per car or (N,) per frame; None if absent


@dataclass(frozen=True)
class SystemResult:
    calibration: Calibration
    cars: tuple[ResultCar, ...]
    # Cars whose posX/posY are single numbers: BrnoCompSpeed's evaluator drops them, so do we.
    scalar_position_ids: tuple[int, ...] = ()
    source: str = ""


Number = float | int


class _CameraCalibrationModel(BaseModel):
    model_config = ConfigDict(extra="ignore")
    vp1: tuple[float, float]
    vp2: tuple[float, float]
    pp: tuple[float, float] | None = None
    scale: Annotated[float, Field(gt=0)]


class _CarModel(BaseModel):
    model_config = ConfigDict(extra="ignore")
    id: int
    frames: list[Number]
    pos_x: list[Number] | Number = Field(alias="posX")
    pos_y: list[Number] | Number = Field(alias="posY")
    speed_kmh: list[Number | None] | Number | None = None

    @field_validator("frames")
    @classmethod
    def _non_empty(cls, v: list[Number]) -> list[Number]:
        if not v:
            raise ValueError("frames is empty; expected at least one frame number")
        return v


class _ResultModel(BaseModel):
    model_config = ConfigDict(extra="ignore")
    camera_calibration: _CameraCalibrationModel
    cars: list[_CarModel]


def _describe(err: ValidationError, limit: int = 5) -> str:
    parts = []
    for e in err.errors()[:limit]:
        loc = ".".join(str(x) for x in e["loc"])
        parts.append(f"{loc}: {e['msg']}")
    more = "" if err.error_count() <= limit else f" (+{err.error_count() - limit} more)"
    return "; ".join(parts) + more


_EXPECTED = (
    'expected {"camera_calibration": {"vp1": [x, y], "vp2": [x, y], "pp": [x, y], "scale": s}, '
    '"cars": [{"id": int, "frames": [...], "posX": [...], "posY": [...]}, ...]}'
)


def system_result_from_dict(raw: Any, source: str = "result", image_size: tuple[int, int] = IMAGE_SIZE) -> SystemResult:
    try:
        model = _ResultModel.model_validate(raw)
    except ValidationError as err:
        raise BrnoFormatError(f"{source}: {_describe(err)}; {_EXPECTED}") from err
    cc = model.camera_calibration
    pp = cc.pp if cc.pp is not None else (image_size[0] / 2.0, image_size[1] / 2.0)
    try:
        cal = Calibration(np.array(cc.vp1), np.array(cc.vp2), np.array(pp), cc.scale)
    except CalibrationError as err:
        raise BrnoFormatError(f"{source}: camera_calibration is not a valid camera: {err}") from err
    cars: list[ResultCar] = []
    scalar_ids: list[int] = []
    for i, c in enumerate(model.cars):
        if not isinstance(c.pos_x, list) or not isinstance(c.pos_y, list):
            scalar_ids.append(c.id)
            continue
        n = len(c.frames)
        if len(c.pos_x) != n or len(c.pos_y) != n:
            raise BrnoFormatError(
                f"{source}: cars[{i}] (id {c.id}): frames, posX, posY have lengths {n}, {len(c.pos_x)}, "
                f"{len(c.pos_y)}; expected three lists of the same length"
            )
        pos = np.column_stack([np.asarray(c.pos_x, dtype=np.float64), np.asarray(c.pos_y, dtype=np.float64)])
        frames = np.asarray(c.frames, dtype=np.float64)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(frames))):
            raise BrnoFormatError(f"{source}: cars[{i}] (id {c.id}) has NaN or infinite frames/positions")
        speed = None
        if c.speed_kmh is not None:
            raw_speed = c.speed_kmh if isinstance(c.speed_kmh, list) else [c.speed_kmh]
            speed = np.array([np.nan if v is None else v for v in raw_speed], dtype=np.float64)
            if speed.size not in (1, n):
                raise BrnoFormatError(
                    f"{source}: cars[{i}] (id {c.id}): speed_kmh has {speed.size} values; "
                    f"expected one number or one per frame ({n})"
                )
        cars.append(ResultCar(c.id, frames, pos, speed))
    return SystemResult(cal, tuple(cars), tuple(scalar_ids), source)


def load_system_result(path: str | Path, image_size: tuple[int, int] = IMAGE_SIZE) -> SystemResult:
    """Read a BrnoCompSpeed system result (or crashcast's ``system.json``)."""
    p = Path(path)
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError as err:
        raise BrnoFormatError(f"{p}: no such file; expected a BrnoCompSpeed result JSON") from err
    except OSError as err:
        raise BrnoFormatError(f"{p}: cannot read ({err.strerror})") from err
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BrnoFormatError(f"{p}: not valid JSON ({err})") from err
    return system_result_from_dict(raw, str(p), image_size)


def system_result_to_dict(result: SystemResult) -> dict:
    """The result in BrnoCompSpeed's JSON format (plus ``speed_kmh`` where known)."""
    cal = result.calibration
    cars = []
    for c in result.cars:
        car: dict[str, Any] = {
            "id": int(c.car_id),
            "frames": [int(f) if float(f).is_integer() else float(f) for f in c.frames],
            "posX": [float(v) for v in c.pos[:, 0]],
            "posY": [float(v) for v in c.pos[:, 1]],
        }
        if c.speed_kmh is not None:
            vals = [None if not np.isfinite(v) else float(v) for v in c.speed_kmh]
            car["speed_kmh"] = vals[0] if len(vals) == 1 else vals
        cars.append(car)
    return {
        "camera_calibration": {
            "vp1": [float(v) for v in cal.vp1],
            "vp2": [float(v) for v in cal.vp2],
            "pp": [float(v) for v in cal.pp],
            "scale": cal.metres_per_unit,
        },
        "cars": cars,
    }
