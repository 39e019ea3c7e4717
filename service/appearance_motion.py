"""How far each vehicle moved on the road between two frames, from its appearance.

A fix is a 3D box fitted to a silhouette, and a silhouette's extremes are a pixel or so uncertain:
far from the camera a pixel is most of a metre of road, so the difference of two fixes 0.04 s apart
says little of the speed (on the development suite's lone cars 60-90 m away, 0.35 m mean error a
frame).  But every pixel of the vehicle moves with it.  Each pixel of the silhouette in the earlier
frame lies on the face of the fitted box its ray enters first, so it has a 3D point; moving the box
by (dx, dy) on the road moves every such point, and the later frame must show the same brightness
where the moved points project.  Gauss-Newton on that photometric error (Lucas-Kanade with the box
as the motion model, all vehicles in one batch) measures the shift from hundreds of pixels at once:
on lone cars 30-90 m away 0.007-0.011 m mean error a frame, on cars 90-120 m away 0.047 m against 0.7 m
(README, "Speed from appearance"; `tests/test_appearance_motion.py`).  Against the fitted box, whose
outline reaches past the body, the shifts come out 0.5-0.9 % short (against the true box, 0.0 % within
60 m); a calibration's error above the road adds its own.

Pixels the box explains wrongly (background inside the silhouette, a neighbour's edge, a reflection)
are down-weighted by Huber weights on their residuals; a shift that did not converge, or that explains the
pixels worse than its start, is not returned.  The shift's covariance is the
Gauss-Newton one scaled by the residual variance and by the number of pixels one independent error
spans (the blur and the codec's blocks correlate neighbours), plus a floor (`floor_m`).

Everything here is numpy over arrays of pixels; images are single-channel float32 (`alignment_image`).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from service.calibration import Calibration
from service.geometry import rays, road_to_image

__all__ = [
    "AppearanceConfig",
    "alignment_image",
    "box_surface_points",
    "road_shifts",
    "silhouette_samples",
    "unexplained_fraction",
]


@dataclass(frozen=True)
class AppearanceConfig:
    """Knobs of the appearance shift: blur, pixel budget, iterations, robustness, noise model."""

    blur_sigma_px: float = 1.0  # smoothing before the comparison: a basin of a few pixels, less noise
    max_points: int = 300  # pixels per vehicle (a grid over its silhouette)
    min_points: int = 30
    erode_px: int = 1  # silhouette pixels this close to its outline are left out (the background mixes in)
    # Also align vehicles measured by their known box (a share of a merged blob, a vehicle the frame's edge
    # cuts) on their pixels inside that box, while no nearer vehicle's box reaches into it and the known
    # vehicles' boxes cover all but `max_unexplained` of the blob (README, "Shares of blobs").
    shares: bool = False
    max_unexplained: float = 0.2
    iterations: int = 6
    huber_k: float = 1.5  # residuals beyond this many robust sigmas weigh less
    pixels_per_error: float = 25.0  # neighbouring pixels share their errors (blur, 8x8 codec blocks)
    max_step_m: float = 3.0  # a shift further than this from its start is no convergence
    floor_m: float = 0.005  # std added (in quadrature) to every shift's: what Gauss-Newton's misses near the camera
    converged_m: float = 1e-3

    def __post_init__(self) -> None:
        if not (self.blur_sigma_px >= 0 and self.huber_k > 0 and self.pixels_per_error > 0 and self.floor_m >= 0):
            raise ValueError(
                "AppearanceConfig: blur_sigma_px and floor_m must be >= 0, huber_k and pixels_per_error > 0"
            )
        if not (1 <= self.min_points <= self.max_points and self.iterations >= 1 and self.erode_px >= 0):
            raise ValueError(
                "AppearanceConfig: expected 1 <= min_points <= max_points, iterations >= 1 and erode_px >= 0, got "
                f"{self.min_points}, {self.max_points}, {self.iterations}, {self.erode_px}"
            )
        if not (self.max_step_m > 0 and self.converged_m > 0):
            raise ValueError("AppearanceConfig: max_step_m and converged_m must be > 0")
        if not 0.0 <= self.max_unexplained <= 1.0:
            raise ValueError(
                f"AppearanceConfig: max_unexplained must be a fraction in [0, 1], got {self.max_unexplained}"
            )


def alignment_image(frame: np.ndarray, sigma_px: float) -> np.ndarray:
    """A frame as the single-channel float32 image the alignment compares (grey, blurred)."""
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
    out = grey.astype(np.float32)
    return cv2.GaussianBlur(out, (0, 0), sigma_px) if sigma_px > 0 else out


def silhouette_samples(
    contour: np.ndarray,
    max_points: int,
    frame_size: tuple[int, int],
    erode_px: int = 1,
    within: np.ndarray | None = None,
) -> np.ndarray:
    """Pixel centres (N,2) inside outline ``contour`` (K,2) and, if given, polygon ``within`` (M,2), eroded
    by ``erode_px`` (its edge mixes in the background), on a regular grid thinned to at most ``max_points``;
    within the frame (w, h)."""
    w, h = frame_size
    mask, (x0, y0) = _outline_mask(contour)
    if mask.shape[0] <= 2 or mask.shape[1] <= 2:
        return np.zeros((0, 2))
    if within is not None:
        keep = np.zeros_like(mask)
        _fill(keep, within, (x0, y0), 1)
        mask &= keep
    if erode_px > 0:
        mask = cv2.erode(mask, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    area = int(mask.sum())
    if area == 0:
        return np.zeros((0, 2))
    step = max(1, int(np.ceil(np.sqrt(area / max(max_points, 1)))))
    ys, xs = np.nonzero(mask[::step, ::step])
    pts = np.column_stack([xs * step + x0, ys * step + y0]).astype(np.float64)
    inside = (pts[:, 0] >= 1) & (pts[:, 0] < w - 2) & (pts[:, 1] >= 1) & (pts[:, 1] < h - 2)
    return pts[inside]


def unexplained_fraction(contour: np.ndarray, hulls: list[np.ndarray]) -> float:
    """The share of the pixels inside outline ``contour`` (K,2) that none of the polygons ``hulls`` (each
    (M,2), image pixels) covers: how much of a blob the vehicles known in it leave unexplained."""
    mask, origin = _outline_mask(contour)
    area = int(mask.sum())
    if area == 0:
        return 0.0
    for poly in hulls:
        _fill(mask, poly, origin, 0)
    return float(mask.sum()) / area


def _outline_mask(contour: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """The pixels inside outline ``contour`` (K,2) as a uint8 mask of its box padded by a pixel, and the
    image position (x0, y0) of the mask's corner."""
    c = np.asarray(contour, dtype=np.float64).reshape(-1, 2)
    x0, y0 = int(np.floor(c[:, 0].min())) - 1, int(np.floor(c[:, 1].min())) - 1
    bw, bh = int(np.ceil(c[:, 0].max())) - x0 + 2, int(np.ceil(c[:, 1].max())) - y0 + 2
    mask = np.zeros((max(bh, 1), max(bw, 1)), np.uint8)
    _fill(mask, c, (x0, y0), 1)
    return mask, (x0, y0)


def _fill(mask: np.ndarray, poly: np.ndarray, origin: tuple[int, int], value: int) -> None:
    cv2.fillPoly(mask, [np.round(np.asarray(poly, dtype=np.float64) - origin).astype(np.int32)], value)


_CAMERAS: weakref.WeakKeyDictionary[Calibration, tuple[np.ndarray, np.ndarray]] = weakref.WeakKeyDictionary()


def _camera(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """(road-from-camera direction matrix (3,3), camera centre in road metres (3,)), built once a calibration
    (it is frozen)."""
    got = _CAMERAS.get(cal)
    if got is None:
        m = np.stack([cal.e_u, cal.e_v, cal.up]) / cal.metres_per_unit  # road axis -> camera vector, per metre
        inv = np.linalg.inv(m.T)
        got = _CAMERAS[cal] = (inv, -inv @ (-cal.offset * cal.normal))
    return got


def box_surface_points(
    cal: Calibration, corners_m: np.ndarray, pts: np.ndarray, owner: np.ndarray | None = None
) -> np.ndarray:
    """Road points (N,3) m where the rays of image points ``pts`` (N,2) enter road-aligned boxes (the visible
    face of a convex box); NaN where a ray misses its box.  ``corners_m``: one box's corners (8,3), or K
    boxes' (K,8,3) with ``owner`` (N,) the box of each point."""
    inv, centre = _camera(cal)
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    d = (rays(cal, p) / cal.focal) @ inv.T  # (p - pp) / f, 1: the rays in road components
    c = np.asarray(corners_m, dtype=np.float64)
    lo, hi = c.min(axis=-2), c.max(axis=-2)
    if c.ndim == 3:
        own = np.zeros(len(p), dtype=np.int64) if owner is None else np.asarray(owner, dtype=np.int64)
        lo, hi = lo[own], hi[own]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - centre) / d, (hi - centre) / d
        enter = np.nanmax(np.minimum(t1, t2), axis=1)
        leave = np.nanmin(np.maximum(t1, t2), axis=1)
    out = centre + enter[:, None] * d
    out[~((leave >= enter) & (enter > 0))] = np.nan
    return out


def _sample(img: np.ndarray, p: np.ndarray) -> np.ndarray:
    return cv2.remap(
        img, p[:, :1].astype(np.float32), p[:, 1:].astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )[:, 0]


def road_shifts(
    cal: Calibration,
    before: np.ndarray,
    after: np.ndarray,
    pts: np.ndarray,
    points_m: np.ndarray,
    owner: np.ndarray,
    start_m: np.ndarray,
    config: AppearanceConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Road shifts (K,2) m of K vehicles between images ``before`` and ``after`` (`alignment_image`).

    ``pts`` (N,2) are pixels of the vehicles in ``before``, ``points_m`` (N,3) their points on the
    vehicles' boxes (`box_surface_points`), ``owner`` (N,) the vehicle of each (0..K-1), ``start_m``
    (K,2) where to start (the fixes' or the filter's shift).  Returns the shifts, their covariances
    (K,2,2) m² and whether each is a measurement (converged, within ``max_step_m`` of its start, and
    explaining its pixels no worse than its start did).
    """
    cfg = config or AppearanceConfig()
    k = len(start_m)
    t = np.array(start_m, dtype=np.float64).reshape(k, 2)
    cov = np.full((k, 2, 2), np.nan)
    ok = np.zeros(k, dtype=bool)
    if k == 0 or len(pts) == 0:
        return t, cov, ok
    owner = np.asarray(owner, dtype=np.int64)
    counts = np.bincount(owner, minlength=k)
    ref = _sample(before, pts)

    def project(shift: np.ndarray) -> np.ndarray:
        """Image points (N,2) of the box points moved by each vehicle's road shift (K,2)."""
        x = points_m.copy()
        x[:, :2] += shift[owner]
        return road_to_image(cal, x)

    eps = 0.01
    # d(image)/d(road shift) of each point, at the start: the shift is a small part of the distance.
    x0 = points_m.copy()
    x0[:, :2] += t[owner]
    p0 = road_to_image(cal, x0)
    jac = np.stack(
        [(road_to_image(cal, x0 + [eps, 0.0, 0.0]) - p0) / eps, (road_to_image(cal, x0 + [0.0, eps, 0.0]) - p0) / eps],
        axis=2,
    )  # (N, 2 image, 2 road)
    start = t.copy()
    step = np.full(k, np.inf)
    err0 = None
    for it in range(cfg.iterations):
        p = project(t)
        cur = _sample(after, p)
        gx = 0.5 * (_sample(after, p + [1.0, 0.0]) - _sample(after, p - [1.0, 0.0]))
        gy = 0.5 * (_sample(after, p + [0.0, 1.0]) - _sample(after, p - [0.0, 1.0]))
        r = cur - ref
        if it == 0:
            err0 = np.bincount(owner, weights=r * r, minlength=k)
        # Huber weights on each vehicle's scale of residuals (the mean absolute one, as a Gaussian's sigma).
        scale = 1.2533 * np.bincount(owner, weights=np.abs(r), minlength=k) / np.maximum(counts, 1)
        s = np.maximum(scale[owner], 1e-3) * cfg.huber_k
        w = np.where(np.abs(r) <= s, 1.0, s / np.maximum(np.abs(r), 1e-12))
        a = gx[:, None] * jac[:, 0, :] + gy[:, None] * jac[:, 1, :]  # (N, 2): d residual / d shift
        wa = w[:, None] * a
        h = np.zeros((k, 2, 2))
        b = np.zeros((k, 2))
        for i in range(2):
            b[:, i] = np.bincount(owner, weights=wa[:, i] * r, minlength=k)
            for j in range(2):
                h[:, i, j] = np.bincount(owner, weights=wa[:, i] * a[:, j], minlength=k)
        det = h[:, 0, 0] * h[:, 1, 1] - h[:, 0, 1] * h[:, 1, 0]
        good = det > 1e-12 * np.maximum(h[:, 0, 0] * h[:, 1, 1], 1e-30)
        dt = np.zeros((k, 2))
        hs = np.where(good[:, None, None], h, np.eye(2))
        dt[good] = -np.linalg.solve(hs[good], b[good][..., None])[..., 0]
        t += dt
        step = np.hypot(dt[:, 0], dt[:, 1])
        if (step[good] < cfg.converged_m).all():
            break
    r = _sample(after, project(t)) - ref
    err = np.bincount(owner, weights=r * r, minlength=k)
    var = err / np.maximum(counts - 2, 1)
    moved = np.hypot(*(t - start).T)
    ok = (
        good
        & (counts >= cfg.min_points)
        & (step < 10 * cfg.converged_m)
        & (moved <= cfg.max_step_m)
        & (err <= err0)
        & np.all(np.isfinite(t), axis=1)
    )
    hi = np.where(ok[:, None, None], h, np.eye(2))
    cov = np.linalg.inv(hi) * (var * cfg.pixels_per_error)[:, None, None] + np.eye(2) * cfg.floor_m**2
    cov[~ok] = np.nan
    return t, cov, ok
