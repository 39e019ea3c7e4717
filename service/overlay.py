"""Drawing helpers: road-plane measurements drawn back into the image.

`draw_road_grid` projects a metre grid on the road plane through a calibration
(`service.geometry.road_to_image`), so anyone can see at a glance whether a calibration
fits: the grid lines must run along the lane markings and the labelled distances must
match the road's known dimensions (lane width, dash length).
"""

from __future__ import annotations

import cv2
import numpy as np

from service.calibration import Calibration
from service.geometry import image_to_road, road_to_image

Extent = tuple[tuple[float, float], tuple[float, float]]


def visible_extent(cal: Calibration, image_size: tuple[int, int], max_dist: float = 80.0) -> Extent:
    """Road-plane box ((x0, x1), (y0, y1)) in metres covering what the image shows.

    Only ground within ``max_dist`` metres of the camera counts (beyond it the grid would
    be a grey smear near the horizon).
    """
    w, h = image_size
    uu, vv = np.meshgrid(np.linspace(0, w - 1, 41), np.linspace(0, h - 1, 25))
    road = image_to_road(cal, np.column_stack([uu.ravel(), vv.ravel()]))
    ok = np.all(np.isfinite(road), axis=1) & (np.hypot(road[:, 0], road[:, 1]) <= max_dist)
    if not np.any(ok):
        raise ValueError("no road plane within view: the calibration puts the whole image above the horizon")
    r = road[ok]
    return ((float(r[:, 0].min()), float(r[:, 0].max())), (float(r[:, 1].min()), float(r[:, 1].max())))


def _polyline(cal: Calibration, pts_road: np.ndarray, w: int, h: int) -> list[np.ndarray]:
    """Image polylines of a densely sampled road line, split where it leaves the view."""
    uv = road_to_image(cal, pts_road)
    ok = np.all(np.isfinite(uv), axis=1) & (np.abs(uv[:, 0]) < 4 * w) & (np.abs(uv[:, 1]) < 4 * h)
    runs, cur = [], []
    for good, p in zip(ok, uv, strict=True):
        if good:
            cur.append(p)
        elif cur:
            runs.append(np.array(cur))
            cur = []
    if cur:
        runs.append(np.array(cur))
    return [np.round(r * 16).astype(np.int32) for r in runs if len(r) >= 2]


def draw_road_grid(
    frame: np.ndarray,
    cal: Calibration,
    step_m: float = 1.0,
    major_m: float = 5.0,
    extent: Extent | None = None,
    colour: tuple[int, int, int] = (0, 220, 255),
    labels: bool = True,
    max_dist: float = 80.0,
) -> np.ndarray:
    """A copy of ``frame`` with the road-plane metre grid drawn into it.

    Minor lines every ``step_m``, thicker major lines every ``major_m`` labelled with their
    road coordinate (x along the traffic, y across it, metres from the camera's foot).
    ``extent`` ((x0, x1), (y0, y1)) defaults to the visible road within ``max_dist``.
    """
    if frame is None or frame.ndim not in (2, 3):
        raise ValueError("frame must be an image array (H, W) or (H, W, 3)")
    if not (np.isfinite(step_m) and step_m > 0 and np.isfinite(major_m) and major_m >= step_m):
        raise ValueError(f"need 0 < step_m <= major_m, got step_m={step_m}, major_m={major_m}")
    out = frame.copy() if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    h, w = out.shape[:2]
    (x0, x1), (y0, y1) = extent if extent is not None else visible_extent(cal, (w, h), max_dist)
    n_lines = (x1 - x0) / step_m + (y1 - y0) / step_m
    if n_lines > 4000:
        raise ValueError(f"grid too dense: {n_lines:.0f} lines for extent {extent} at step {step_m} m")
    overlay = out.copy()
    ratio = max(1, int(round(major_m / step_m)))

    def ticks(lo: float, hi: float) -> np.ndarray:
        k0, k1 = int(np.ceil(lo / step_m)), int(np.floor(hi / step_m))
        return np.arange(k0, k1 + 1)

    samples = 200
    label_pts: list[tuple[str, np.ndarray]] = []
    for axis in (0, 1):
        lo, hi = (x0, x1) if axis == 0 else (y0, y1)
        olo, ohi = (y0, y1) if axis == 0 else (x0, x1)
        s = np.linspace(olo, ohi, samples)
        for k in ticks(lo, hi):
            val = k * step_m
            pts = (
                np.column_stack([np.full(samples, val), s])
                if axis == 0
                else np.column_stack([s, np.full(samples, val)])
            )
            major = k % ratio == 0
            for run in _polyline(cal, pts, w, h):
                cv2.polylines(overlay, [run], False, colour, 2 if major else 1, cv2.LINE_AA, 4)
            if major and labels:
                # x labels near one edge of the grid, y labels a fifth of the way along it, so
                # that the two families of labels do not pile up on each other
                at = 4 if axis == 0 else len(pts) // 5
                anchor = road_to_image(cal, pts[at : at + 1])[0]
                name = f"x={val:g} m" if axis == 0 else f"y={val:g} m"
                label_pts.append((name, anchor))
    out = cv2.addWeighted(overlay, 0.75, out, 0.25, 0.0)
    for name, p in label_pts:
        if np.all(np.isfinite(p)) and 0 <= p[0] < w - 10 and 10 <= p[1] < h:
            org = (int(p[0]) + 3, int(p[1]) - 3)
            cv2.putText(out, name, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, name, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out
