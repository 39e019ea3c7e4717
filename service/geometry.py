"""Image <-> road-plane projection, vectorised over N points (DESIGN.md step 1).

Road coordinates are metres: ``x`` along the traffic (towards vp1), ``y`` across it,
``z`` the height above the road, with the origin at the foot of the camera.  Points that
do not reach the road (on or above the horizon, or behind the camera) come back as NaN.
"""

from __future__ import annotations

import numpy as np

from service.calibration import Calibration


def rays(cal: Calibration, points: np.ndarray) -> np.ndarray:
    """Camera-centred rays ``[p - c, f]`` (N,3) for image points (N,2)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.empty((len(pts), 3))
    out[:, :2] = pts - cal.pp
    out[:, 2] = cal.focal
    return out


def image_to_plane(cal: Calibration, points: np.ndarray) -> np.ndarray:
    """Camera-centred 3-D points (plane units) where the rays meet the road plane."""
    g = rays(cal, points)
    denom = g @ cal.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -cal.offset / denom
    t = np.where(t > 0, t, np.nan)
    return g * t[:, None]


def image_to_road(cal: Calibration, points: np.ndarray) -> np.ndarray:
    """Road coordinates (N,2) in metres of image points (N,2)."""
    X = image_to_plane(cal, points)
    basis = np.stack([cal.e_u, cal.e_v], axis=1)
    return (X @ basis) * cal.metres_per_unit


def road_to_camera(cal: Calibration, xyz: np.ndarray) -> np.ndarray:
    """Camera-centred 3-D points (plane units) of road points (N,2) or (N,3) in metres."""
    p = np.asarray(xyz, dtype=np.float64)
    p = p.reshape(-1, p.shape[-1]) if p.ndim else p.reshape(1, -1)
    s = cal.metres_per_unit
    X = np.outer(p[:, 0] / s, cal.e_u) + np.outer(p[:, 1] / s, cal.e_v)
    X -= cal.offset * cal.normal
    if p.shape[1] > 2:
        X += np.outer(p[:, 2] / s, cal.up)
    return X


def camera_to_image(cal: Calibration, X: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-centred points; NaN for points behind the camera."""
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(z > 0, cal.focal / z, np.nan)
    return X[:, :2] * k[:, None] + cal.pp


def road_to_image(cal: Calibration, xyz: np.ndarray) -> np.ndarray:
    """Image points (N,2) of road points (N,2) or points at a height (N,3), metres."""
    arr = np.asarray(xyz, dtype=np.float64)
    lead = arr.shape[:-1]
    out = camera_to_image(cal, road_to_camera(cal, arr.reshape(-1, arr.shape[-1])))
    return out.reshape(*lead, 2)


def road_distance(cal: Calibration, pairs: np.ndarray) -> np.ndarray:
    """Road distances in metres for image point pairs (N,4) ``[x1, y1, x2, y2]``."""
    pr = np.asarray(pairs, dtype=np.float64).reshape(-1, 4)
    a = image_to_road(cal, pr[:, 0:2])
    b = image_to_road(cal, pr[:, 2:4])
    return np.linalg.norm(a - b, axis=1)


def horizon_line(cal: Calibration) -> np.ndarray:
    """Homogeneous image line through vp1 and vp2 (the road's vanishing line)."""
    line = np.cross(cal.vp1_h, cal.vp2_h)
    return line / np.hypot(line[0], line[1])
