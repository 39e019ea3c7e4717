"""The calibration file, in both forms of DESIGN.md, validated with pydantic.

* vanishing points: ``{"vp1": [x, y], "vp2": [x, y], "pp": [x, y], "scale": s}``
  (BrnoCompSpeed's ``camera_calibration``; ``pp`` and ``scale`` optional);
* line groups: ``{"lines_u": [[x1, y1, x2, y2], ...], "lines_v": [...],
  "reference": {"points": [[x, y], [x, y]], "distance_m": d}, "pp": [x, y],
  "image_size": [w, h]}`` (``scale`` may replace ``reference``).

Without ``pp`` the principal point is the image centre, taken from ``image_size`` in the
file or from the caller (the video's frame size).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from service.calibration import Calibration, CalibrationError, calibrate_from_lines

Point = tuple[float, float]
Segment = tuple[float, float, float, float]
Size = tuple[Annotated[int, Field(gt=0)], Annotated[int, Field(gt=0)]]


def _check_finite(values: Any, name: str) -> Any:
    flat = np.asarray(values, dtype=np.float64).ravel()
    if not np.all(np.isfinite(flat)):
        raise ValueError(f"{name} must be finite numbers (no NaN or infinity)")
    return values


class _Strict(BaseModel):
    model_config = ConfigDict(extra="ignore", allow_inf_nan=True)


class Reference(_Strict):
    points: tuple[Point, Point]
    distance_m: Annotated[float, Field(gt=0)]

    @field_validator("points")
    @classmethod
    def _finite_points(cls, v: tuple[Point, Point]) -> tuple[Point, Point]:
        return _check_finite(v, "reference.points")

    @field_validator("distance_m")
    @classmethod
    def _finite_distance(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("reference.distance_m must be a finite number of metres")
        return v


class VanishingPointCalibration(_Strict):
    vp1: Point
    vp2: Point
    pp: Point | None = None
    scale: Annotated[float, Field(gt=0)] | None = None
    image_size: Size | None = None

    @field_validator("vp1", "vp2", "pp")
    @classmethod
    def _finite(cls, v: Point | None, info: Any) -> Point | None:
        return v if v is None else _check_finite(v, info.field_name)

    @field_validator("scale")
    @classmethod
    def _finite_scale(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("scale must be a finite number of metres per plane unit")
        return v


class LineGroupCalibration(_Strict):
    lines_u: list[Segment] = Field(description="segments along the traffic direction")
    lines_v: list[Segment] = Field(description="segments across the road, on the road plane")
    reference: Reference | None = None
    scale: Annotated[float, Field(gt=0)] | None = None
    pp: Point | None = None
    image_size: Size | None = None

    @field_validator("lines_u", "lines_v")
    @classmethod
    def _segments(cls, v: list[Segment], info: Any) -> list[Segment]:
        if len(v) < 2:
            raise ValueError(f"{info.field_name}: {len(v)} segment(s) given; at least 2 are needed")
        return _check_finite(v, info.field_name)


def _principal_point(pp: Point | None, *sizes: tuple[int, int] | None) -> np.ndarray:
    if pp is not None:
        return np.asarray(pp, dtype=np.float64)
    for size in sizes:
        if size is not None:
            return np.array([size[0] / 2.0, size[1] / 2.0])
    raise CalibrationError("no principal point: give 'pp' [x, y] or 'image_size' [w, h] (the image centre is used)")


def _format_errors(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(root)"
        parts.append(f"{loc}: {e['msg']}")
    return "; ".join(parts)


def check_fits(pp: np.ndarray, image_size: tuple[int, int] | None, declared: Size | None = None) -> None:
    """A calibration made for other images than the camera's (``image_size``, its frames) measures nothing right.

    Refused: a principal point ``pp`` outside the frame (a traffic camera's lies near the centre: outside,
    the calibration is another resolution's or another camera's), and a ``declared`` image size that differs.
    """
    if image_size is None:
        return
    w, h = int(image_size[0]), int(image_size[1])
    if declared is not None and (int(declared[0]), int(declared[1])) != (w, h):
        raise CalibrationError(
            f"the calibration is for {int(declared[0])}x{int(declared[1])} images but the frames are {w}x{h}; "
            "expected a calibration made on this camera's frames at their resolution"
        )
    if not (0.0 <= pp[0] <= w and 0.0 <= pp[1] <= h):
        raise CalibrationError(
            f"the principal point ({pp[0]:g}, {pp[1]:g}) lies outside the {w}x{h} frame; "
            "expected a calibration made on this camera's frames at their resolution (is it another image size's?)"
        )


def calibration_from_dict(data: Any, image_size: tuple[int, int] | None = None) -> Calibration:
    """Parse either calibration form; every problem is a `CalibrationError` naming it.

    ``image_size`` (width, height) is that of the frames the calibration will measure, when known: it
    gives the principal point where the calibration has none, and a calibration that does not fit
    those frames is refused (`check_fits`).
    """
    if not isinstance(data, dict):
        raise CalibrationError(
            f"calibration must be a JSON object, got {type(data).__name__}; expected "
            "{'vp1','vp2','pp','scale'} or {'lines_u','lines_v','reference'}"
        )
    try:
        if "lines_u" in data or "lines_v" in data:
            lg = LineGroupCalibration.model_validate(data)
            if lg.reference is None and lg.scale is None:
                raise CalibrationError("line-group calibration needs a 'reference' {points, distance_m} or a 'scale'")
            pp = _principal_point(lg.pp, lg.image_size, image_size)
            check_fits(pp, image_size, lg.image_size)
            ref = None if lg.reference is None else (np.asarray(lg.reference.points), lg.reference.distance_m)
            return calibrate_from_lines(np.asarray(lg.lines_u), np.asarray(lg.lines_v), pp, ref, lg.scale)
        if "vp1" in data or "vp2" in data:
            vp = VanishingPointCalibration.model_validate(data)
            pp = _principal_point(vp.pp, vp.image_size, image_size)
            check_fits(pp, image_size, vp.image_size)
            return Calibration(np.asarray(vp.vp1), np.asarray(vp.vp2), pp, vp.scale)
    except ValidationError as err:
        raise CalibrationError(f"invalid calibration: {_format_errors(err)}") from None
    raise CalibrationError(
        "unrecognised calibration: expected keys vp1, vp2 (and optionally pp, scale) or "
        f"lines_u, lines_v, reference; got {sorted(data)}"
    )


def load_calibration(path: str | Path, image_size: tuple[int, int] | None = None) -> Calibration:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as err:
        raise CalibrationError(f"cannot read calibration file {p}: {err.strerror}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise CalibrationError(f"{p} is not valid JSON: {err.msg} at line {err.lineno}") from None
    return calibration_from_dict(data, image_size)


def save_calibration(cal: Calibration, path: str | Path) -> None:
    """Write atomically (temp file + rename) so a reader never sees half a calibration."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(cal.to_dict(), fh, indent=1)
    os.replace(tmp, p)
