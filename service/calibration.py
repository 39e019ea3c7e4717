"""Camera calibration from two vanishing points (DESIGN.md step 1).

Conventions follow BrnoCompSpeed (`code/loading.py`) so that its published `scale`
values measure metres here too: the camera centre is ``C = [c, 0]`` in a pixel-unit
3-D frame whose image plane is ``z = f``; the road plane is ``n·X + 10 = 0`` with ``n``
the unit normal whose z-component is positive; metres are ``scale`` times plane units.

Internally every 3-D quantity is kept relative to the camera centre (``X - C``), so a
ray through pixel ``p`` is simply ``g = [p - c, f]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PLANE_OFFSET = 10.0


class CalibrationError(ValueError):
    """A calibration input that cannot describe a real camera over a road."""


def _finite(name: str, arr: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name} contains NaN or infinite values; expected finite numbers")
    return arr


def segments_to_lines(segments: np.ndarray) -> np.ndarray:
    """Homogeneous lines (N,3), normalised so that (a, b) is a unit normal."""
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    p1 = np.column_stack([seg[:, 0:2], np.ones(len(seg))])
    p2 = np.column_stack([seg[:, 2:4], np.ones(len(seg))])
    lines = np.cross(p1, p2)
    norm = np.hypot(lines[:, 0], lines[:, 1])
    return lines / norm[:, None]


def vanishing_point(segments: np.ndarray, group: str = "group") -> np.ndarray:
    """Least-squares intersection of image segments, as a unit homogeneous 3-vector.

    Each segment's normalised line is weighted by its length, so long, well-measured
    segments count more; the answer is the smallest right singular vector.  The point
    may lie far away or at infinity (third coordinate ~ 0): it is never dehomogenised
    here.
    """
    seg = np.asarray(segments, dtype=np.float64)
    if seg.ndim != 2 or seg.shape[1] != 4:
        raise CalibrationError(f"{group}: expected a list of segments [x1, y1, x2, y2], got shape {seg.shape}")
    _finite(group, seg)
    if len(seg) < 2:
        raise CalibrationError(f"{group}: {len(seg)} segment(s) given; at least 2 are needed to find a vanishing point")
    lengths = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    if np.any(lengths < 1e-6):
        bad = int(np.argmin(lengths))
        raise CalibrationError(f"{group}: segment {bad} has zero length; expected two distinct ends")
    lines = segments_to_lines(seg) * lengths[:, None]
    _, sv, vt = np.linalg.svd(lines)
    if sv[1] <= 1e-9 * sv[0]:
        raise CalibrationError(f"{group}: all segments lie on one image line; expected at least two distinct lines")
    vp = vt[-1]
    return vp / np.linalg.norm(vp)


def _direction(vp_h: np.ndarray, pp: np.ndarray, focal: float) -> np.ndarray:
    """Unit 3-D direction (camera-centred) of a homogeneous vanishing point, z >= 0."""
    d = np.array([vp_h[0] - pp[0] * vp_h[2], vp_h[1] - pp[1] * vp_h[2], focal * vp_h[2]])
    if d[2] < 0:
        d = -d
    return d / np.linalg.norm(d)


def focal_from_vps(vp1_h: np.ndarray, vp2_h: np.ndarray, pp: np.ndarray) -> float:
    """``f = sqrt(-(u-c)·(v-c))`` in homogeneous form; raises when impossible."""
    w1, w2 = vp1_h[2], vp2_h[2]
    scale = max(np.abs(vp1_h).max(), np.abs(vp2_h).max())
    if abs(w1) <= 1e-12 * scale or abs(w2) <= 1e-12 * scale:
        which = "vp1 (along the road)" if abs(w1) <= 1e-12 * scale else "vp2 (across the road)"
        raise CalibrationError(
            f"{which} is at infinity (its lines are parallel in the image), so the focal length "
            "is not determined; expected lines that converge, however slightly"
        )
    a = vp1_h[:2] - pp * w1
    b = vp2_h[:2] - pp * w2
    prod = float(np.dot(a, b) / (w1 * w2))
    if not prod < 0:
        raise CalibrationError(
            f"(vp1-pp)·(vp2-pp) = {prod:.6g} >= 0: these vanishing points cannot belong to "
            "perpendicular road directions seen by one camera; expected a negative dot product "
            "(vp1 and vp2 on opposite sides of the principal point)"
        )
    return float(np.sqrt(-prod))


@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated camera over a planar road.

    Road coordinates are metres, ``x`` along the traffic (towards vp1), ``y`` across it
    (towards vp2), origin at the foot of the camera; ``z`` is the height above the road.
    """

    vp1: np.ndarray
    vp2: np.ndarray
    pp: np.ndarray
    scale: float | None = None
    focal: float = field(init=False)
    e_u: np.ndarray = field(init=False)
    e_v: np.ndarray = field(init=False)
    normal: np.ndarray = field(init=False)
    up: np.ndarray = field(init=False)
    # Signed camera-to-road distance in plane units: road points satisfy n·X = -offset.
    offset: float = field(init=False)
    vp3: np.ndarray = field(init=False)  # homogeneous image of the road normal

    def __post_init__(self) -> None:
        vp1 = _finite("vp1", np.asarray(self.vp1, dtype=np.float64).reshape(-1))
        vp2 = _finite("vp2", np.asarray(self.vp2, dtype=np.float64).reshape(-1))
        pp = _finite("pp", np.asarray(self.pp, dtype=np.float64).reshape(2))
        vp1_h = vp1 if vp1.size == 3 else np.append(vp1, 1.0)
        vp2_h = vp2 if vp2.size == 3 else np.append(vp2, 1.0)
        if np.linalg.norm(np.cross(vp1_h / np.linalg.norm(vp1_h), vp2_h / np.linalg.norm(vp2_h))) < 1e-12:
            raise CalibrationError(
                "vp1 and vp2 are the same point (are all segments parallel, or both groups along one direction?); "
                "expected one group along the road and one across it"
            )
        if self.scale is not None and not (np.isfinite(self.scale) and self.scale > 0):
            raise CalibrationError(f"scale must be a positive finite number of metres per unit, got {self.scale}")
        f = focal_from_vps(vp1_h, vp2_h, pp)
        e_u = _direction(vp1_h, pp, f)
        e_v = _direction(vp2_h, pp, f)
        w = np.cross(e_u, e_v)
        n = w / np.linalg.norm(w)
        if n[2] < 0 or (n[2] == 0 and n[1] > 0):
            n = -n
        brno_offset = float(np.dot(n, [pp[0], pp[1], 0.0]) + PLANE_OFFSET)
        if abs(brno_offset) < 1e-9:
            raise CalibrationError("the camera lies in the road plane; expected a camera above the road")
        # Brno's plane n·X + 10 = 0 may lie behind the camera (its mirror image gives the
        # same distances).  We want the physical road: the side of the horizon where image
        # y grows, i.e. rays with sign(n·g) = sign(n_y).  Keep |offset|, fix its sign.
        side = np.sign(n[1]) if abs(n[1]) > 1e-12 else 1.0
        offset = -side * abs(brno_offset)
        vp3 = np.array([f * n[0] + pp[0] * n[2], f * n[1] + pp[1] * n[2], n[2]])
        put = object.__setattr__
        put(self, "vp1", vp1_h[:2] / vp1_h[2])
        put(self, "vp2", vp2_h[:2] / vp2_h[2])
        put(self, "pp", pp)
        put(self, "scale", None if self.scale is None else float(self.scale))
        put(self, "focal", f)
        put(self, "e_u", e_u)
        put(self, "e_v", e_v)
        put(self, "normal", n)
        put(self, "up", np.sign(offset) * n)
        put(self, "offset", offset)
        put(self, "vp3", vp3 / np.linalg.norm(vp3))

    @property
    def metres_per_unit(self) -> float:
        if self.scale is None:
            raise CalibrationError("this calibration has no scale; give 'scale' or a reference length in metres")
        return self.scale

    @property
    def camera_height_m(self) -> float:
        return abs(self.offset) * self.metres_per_unit

    @property
    def vp1_h(self) -> np.ndarray:
        return np.append(self.vp1, 1.0)

    @property
    def vp2_h(self) -> np.ndarray:
        return np.append(self.vp2, 1.0)

    def vanishing_points_h(self) -> np.ndarray:
        """(3,3) homogeneous u, v, w (rows)."""
        return np.stack([self.vp1_h, self.vp2_h, self.vp3])

    def with_scale(self, scale: float) -> Calibration:
        return Calibration(self.vp1, self.vp2, self.pp, scale)

    def to_dict(self) -> dict:
        out = {
            "vp1": [float(v) for v in self.vp1],
            "vp2": [float(v) for v in self.vp2],
            "pp": [float(v) for v in self.pp],
            "scale": self.scale,
            "focal": self.focal,
        }
        return out


def calibrate_from_lines(
    lines_u: np.ndarray,
    lines_v: np.ndarray,
    pp: np.ndarray,
    reference: tuple[np.ndarray, float] | None = None,
    scale: float | None = None,
) -> Calibration:
    """Calibration from two groups of road-parallel segments and one known length."""
    vp1 = vanishing_point(lines_u, "lines_u (along the road)")
    vp2 = vanishing_point(lines_v, "lines_v (across the road)")
    cal = Calibration(vp1, vp2, pp, scale)
    if reference is not None:
        points, metres = reference
        cal = cal.with_scale(scale_from_reference(cal, np.asarray(points, dtype=np.float64), metres))
    return cal


def scale_from_reference(cal: Calibration, points: np.ndarray, metres: float) -> float:
    """Metres per plane unit from two image points a known road distance apart."""
    from service.geometry import image_to_plane

    pts = _finite("reference points", np.asarray(points, dtype=np.float64).reshape(-1, 2))
    if pts.shape != (2, 2):
        raise CalibrationError(f"reference needs exactly two image points, got {len(pts)}")
    if not (np.isfinite(metres) and metres > 0):
        raise CalibrationError(f"reference distance must be a positive number of metres, got {metres}")
    if np.hypot(*(pts[0] - pts[1])) < 1e-6:
        raise CalibrationError("reference points coincide (zero length); expected two distinct points")
    plane = image_to_plane(cal, pts)
    if not np.all(np.isfinite(plane)):
        raise CalibrationError(
            "a reference point lies on or above the horizon, not on the road; "
            "expected both points below the vanishing line"
        )
    units = float(np.linalg.norm(plane[0] - plane[1]))
    return float(metres) / units
