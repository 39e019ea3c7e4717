"""PNG/JPEG rendering for the API: calibration preview (metre grid) and the danger-map snapshot."""

from __future__ import annotations

import importlib
from typing import Any

import cv2
import numpy as np

from service.calibration import Calibration, CalibrationError
from service.geometry import horizon_line, image_to_road, road_to_image

MAX_PREVIEW_SIDE = 4096


def decode_jpeg(data: bytes | None) -> np.ndarray | None:
    if not data:
        return None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return img


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _nice_step(span: float, max_lines: int) -> float:
    for step in (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500):
        if span / step <= max_lines:
            return float(step)
    return 1000.0


def draw_grid_fallback(frame: np.ndarray, cal: Calibration) -> np.ndarray:
    """The road's metre grid projected into ``frame`` (lines of constant x and y), and the horizon."""
    img = frame.copy()
    h, w = img.shape[:2]
    # Horizon (vanishing line) first: it shows at a glance whether vp1/vp2 are plausible.
    a, b, c = horizon_line(cal)
    if abs(b) > 1e-9:
        p0, p1 = (0, -c / b), (w, -(c + a * w) / b)
        if all(np.isfinite(v) and abs(v) < 1e6 for v in (p0[1], p1[1])):
            cv2.line(img, (0, int(p0[1])), (w, int(p1[1])), (255, 0, 255), 1, cv2.LINE_AA)
    if cal.scale is None:
        cv2.putText(img, "no scale: metre grid not drawn", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2)
        return img
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 48), np.linspace(0, h - 1, 48))
    road = image_to_road(cal, np.column_stack([gx.ravel(), gy.ravel()]))
    road = road[np.all(np.isfinite(road), axis=1)]
    if len(road) < 4:
        return img
    x_lo, x_hi = np.percentile(road[:, 0], [1, 99])
    y_lo, y_hi = np.percentile(road[:, 1], [1, 99])
    # Far away the grid is a smudge: stop at 300 m from the nearest visible road point.
    x_hi = min(x_hi, x_lo + 300.0)
    sx, sy = _nice_step(x_hi - x_lo, 30), _nice_step(y_hi - y_lo, 40)
    xs = np.arange(np.floor(x_lo / sx) * sx, x_hi + sx, sx)
    ys = np.arange(np.floor(y_lo / sy) * sy, y_hi + sy, sy)
    t = np.linspace(0.0, 1.0, 64)

    def poly(pts: np.ndarray, colour: tuple[int, int, int]) -> None:
        img_pts = road_to_image(cal, pts)
        ok = np.all(np.isfinite(img_pts), axis=1) & np.all(np.abs(img_pts) < 1e5, axis=1)
        if ok.sum() >= 2:
            cv2.polylines(img, [np.round(img_pts[ok]).astype(np.int32)], False, colour, 1, cv2.LINE_AA)

    for x in xs:
        poly(np.column_stack([np.full_like(t, x), ys[0] + t * (ys[-1] - ys[0])]), (0, 255, 255))
    for y in ys:
        poly(np.column_stack([xs[0] + t * (xs[-1] - xs[0]), np.full_like(t, y)]), (0, 200, 0))
    label = f"grid: {sx:g} m along, {sy:g} m across"
    cv2.putText(img, label, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def calibration_preview(frame: np.ndarray | None, cal: Calibration) -> bytes:
    """PNG of the metre grid drawn into the latest frame (a black frame of the calibration's size without one)."""
    if frame is None:
        w = int(np.clip(round(2 * cal.pp[0]), 64, MAX_PREVIEW_SIDE))
        h = int(np.clip(round(2 * cal.pp[1]), 64, MAX_PREVIEW_SIDE))
        frame = np.zeros((h, w, 3), np.uint8)
    drawer: Any = None
    try:
        drawer = getattr(importlib.import_module("service.overlay"), "draw_road_grid", None)
    except ImportError:
        drawer = None
    try:
        out = drawer(frame, cal) if drawer is not None else draw_grid_fallback(frame, cal)
    except (CalibrationError, ValueError):  # e.g. no scale: the fallback still draws the horizon
        out = draw_grid_fallback(frame, cal)
    return png(out)


def danger_png(snapshot: dict[str, Any], min_side: int = 512) -> bytes:
    """Colour PNG of a danger-map snapshot (``danger`` rows = y, cols = x, values 0..1); +x to the right."""
    values = snapshot.get("danger", snapshot.get("values"))
    arr = np.asarray(values if values is not None else [], dtype=np.float64)
    if arr.ndim != 2 or arr.size == 0:
        arr = np.zeros((1, 1))
    arr = np.nan_to_num(np.clip(arr, 0.0, 1.0))
    img = cv2.applyColorMap(np.round(arr * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    img = img[::-1]  # y up, as on a map of the road
    k = max(1, int(np.ceil(min_side / max(arr.shape))))
    k = min(k, max(1, MAX_PREVIEW_SIDE // max(arr.shape)))
    img = cv2.resize(img, (arr.shape[1] * k, arr.shape[0] * k), interpolation=cv2.INTER_NEAREST)
    return png(img)
