"""Plain dataclasses passed between pipeline stages inside one process."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

VEHICLE_CLASSES = ("car", "bus", "truck", "motorcycle")


@dataclass
class Detection:
    """One vehicle in one frame, in full-resolution image pixels."""

    box: np.ndarray  # (4,) float: x1, y1, x2, y2
    score: float
    cls: str  # one of VEHICLE_CLASSES
    contour: np.ndarray | None = None  # (K, 2) float outline (mask contour or box corners)


@dataclass
class Track:
    """A tracked vehicle as the tracker reports it after `update`."""

    id: int
    box: np.ndarray  # (4,) float, the filtered box
    cls: str
    score: float
    contour: np.ndarray | None = None  # contour of the detection matched this frame, if any
    hits: int = 0
    age: int = 0
    time_since_update: int = 0
    confirmed: bool = False
    extra: dict = field(default_factory=dict)
