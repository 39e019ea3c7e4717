"""Vehicle kinds, sizes and paint, and the box geometry shared by motion, render and truth.

Corner order (footprint and 3D box): 0 front-left, 1 front-right, 2 rear-right,
3 rear-left on the road (left/right as the driver sees them in the world), then
4-7 the same corners on the roof (4 above 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("car", "van", "truck")
# What a COCO-trained detector calls each kind.
REPORT_CLASS = {"car": "car", "van": "car", "truck": "truck"}

# (length, width, height) ranges in metres: typical European passenger cars, panel vans
# and rigid/box trucks.
SIZE_RANGES = {
    "car": ((4.0, 4.9), (1.72, 1.9), (1.42, 1.62)),
    "van": ((4.9, 5.9), (1.95, 2.05), (1.9, 2.5)),
    "truck": ((8.0, 12.0), (2.45, 2.55), (3.2, 3.9)),
}
KIND_WEIGHTS = {"car": 0.72, "van": 0.16, "truck": 0.12}

# Body colours (BGR) with the frequency of real fleets: white, grey, black, silver, blue, red...
PAINT = np.array(
    [
        [235, 235, 232],
        [128, 128, 126],
        [38, 38, 40],
        [192, 192, 188],
        [150, 70, 30],
        [40, 40, 180],
        [60, 110, 40],
        [30, 150, 210],
        [90, 60, 60],
    ],
    dtype=np.float64,
)
PAINT_WEIGHTS = np.array([0.26, 0.18, 0.11, 0.15, 0.09, 0.09, 0.04, 0.04, 0.04])


@dataclass(frozen=True)
class VehicleBody:
    kind: str
    length: float
    width: float
    height: float
    colour: tuple[float, float, float]  # BGR

    @property
    def cls(self) -> str:
        return REPORT_CLASS[self.kind]

    @property
    def mass(self) -> float:
        """Rough mass in kg (for the momentum exchange of a crash)."""
        return (
            {"car": 1400.0, "van": 2300.0, "truck": 11000.0}[self.kind]
            * self.length
            / np.mean(SIZE_RANGES[self.kind][0])
        )


def sample_body(rng: np.random.Generator, kind: str | None = None) -> VehicleBody:
    if kind is None:
        kind = str(rng.choice(KINDS, p=[KIND_WEIGHTS[k] for k in KINDS]))
    if kind not in SIZE_RANGES:
        raise ValueError(f"unknown vehicle kind {kind!r}; expected one of {KINDS}")
    (l0, l1), (w0, w1), (h0, h1) = SIZE_RANGES[kind]
    colour = PAINT[rng.choice(len(PAINT), p=PAINT_WEIGHTS)] * rng.uniform(0.92, 1.05)
    if kind == "truck" and rng.random() < 0.5:
        colour = np.array([225.0, 228.0, 228.0])  # white box bodies are the commonest
    return VehicleBody(
        kind,
        float(rng.uniform(l0, l1)),
        float(rng.uniform(w0, w1)),
        float(rng.uniform(h0, h1)),
        tuple(float(c) for c in np.clip(colour, 0, 255)),
    )


def footprints(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Footprint corners (N,4,2) of boxes centred at (x, y) heading ``heading`` radians."""
    c, s = np.cos(heading), np.sin(heading)
    fx, fy = c * length / 2, s * length / 2  # half-length along the heading
    lx, ly = -s * width / 2, c * width / 2  # half-width to the vehicle's left
    out = np.empty((len(np.atleast_1d(x)), 4, 2))
    out[:, 0, 0], out[:, 0, 1] = x + fx + lx, y + fy + ly
    out[:, 1, 0], out[:, 1, 1] = x + fx - lx, y + fy - ly
    out[:, 2, 0], out[:, 2, 1] = x - fx - lx, y - fy - ly
    out[:, 3, 0], out[:, 3, 1] = x - fx + lx, y - fy + ly
    return out


def boxes3d(fp: np.ndarray, height: np.ndarray) -> np.ndarray:
    """World corners (N,8,3): the footprint on z = 0 then the roof at z = height."""
    n = len(fp)
    out = np.zeros((n, 8, 3))
    out[:, :4, :2] = fp
    out[:, 4:, :2] = fp
    out[:, 4:, 2] = np.asarray(height, dtype=np.float64).reshape(n, 1)
    return out
