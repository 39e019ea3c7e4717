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
    """Road coordinates (N,2) in metres of image points (N,2).

    Same maths as ``image_to_plane`` followed by the road basis, folded into one affine map
    of the pixel coordinates per output and done column by column: a (N,2) @ (2,3) product
    goes to multi-threaded BLAS, which is slower than plain elementwise passes for so thin
    a matrix (and much slower when the cores are shared).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    # Columns: the ray g = [p - c, f] dotted with n, e_u, e_v is  x*B[0] + y*B[1] + k.
    B = np.stack([cal.normal, cal.e_u, cal.e_v], axis=1)
    k = cal.focal * B[2] - cal.pp @ B[:2]
    x, y = pts[:, 0], pts[:, 1]
    den = x * B[0, 0]
    den += y * B[1, 0]
    den += k[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.divide(-cal.offset * cal.metres_per_unit, den)
    t[~(t > 0)] = np.nan  # on or above the horizon: the ray never meets the road
    out = np.empty((len(pts), 2))
    for j in (1, 2):
        o = out[:, j - 1]
        np.multiply(x, B[0, j], out=o)
        o += y * B[1, j]
        o += k[j]
        o *= t
    return out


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
    """Image points (N,2) of road points (N,2) or points at a height (N,3), metres.

    ``camera_to_image(road_to_camera(...))`` done column by column (see `image_to_road`).
    """
    arr = np.asarray(xyz, dtype=np.float64)
    lead = arr.shape[:-1]
    if arr.ndim == 0 or arr.shape[-1] < 2:
        raise ValueError(f"road points must be (N, 2) [x, y] or (N, 3) [x, y, z] metres, got shape {arr.shape}")
    p = arr.reshape(-1, arr.shape[-1])
    dims = min(p.shape[1], 3)
    M = np.stack([cal.e_u, cal.e_v, cal.up][:dims]) / cal.metres_per_unit  # (dims, 3)
    c = -cal.offset * cal.normal
    X = np.empty((3, len(p)))
    for j in range(3):
        np.multiply(p[:, 0], M[0, j], out=X[j])
        for i in range(1, dims):
            X[j] += p[:, i] * M[i, j]
        X[j] += c[j]
    z = X[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.divide(cal.focal, z)
    k[~(z > 0)] = np.nan  # behind the camera
    out = np.empty((len(p), 2))
    for j in range(2):
        np.multiply(X[j], k, out=out[:, j])
        out[:, j] += cal.pp[j]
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
