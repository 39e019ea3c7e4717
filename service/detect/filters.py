"""The paper's three detection filters, vectorised over all detections of a frame.

1. not too small (box width, height and area in pixels);
2. inside the road region: a polygon in the camera config; a detection passes when its road-contact point
   (the box's bottom centre) is inside, or, in ``contour`` mode, when at least `min_inside` of its contour
   points are;
3. fully visible: the box keeps `margin` pixels from every frame border (a vehicle cut by the border has a
   wrong outline, hence a wrong 3D box).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.types import Detection


class FilterError(ValueError):
    """A filter was given a malformed polygon, box array or frame size."""


def boxes_of(detections: list[Detection]) -> np.ndarray:
    """(N, 4) float array of the detections' boxes (an empty (0, 4) array for none)."""
    if not detections:
        return np.zeros((0, 4))
    return np.asarray([d.box for d in detections], dtype=np.float64).reshape(-1, 4)


def _check_boxes(boxes: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 4:
        raise FilterError(f"boxes must be an (N, 4) array of x1, y1, x2, y2, got shape {b.shape}")
    return b


def check_polygon(polygon: np.ndarray | list) -> np.ndarray:
    """An (P, 2) float polygon with P >= 3 finite vertices, or a FilterError saying what was wrong."""
    p = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise FilterError(f"road polygon must be a list of at least 3 [x, y] image points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise FilterError("road polygon has non-finite coordinates")
    return p


def min_size_mask(
    boxes: np.ndarray, min_width: float = 0.0, min_height: float = 0.0, min_area: float = 0.0
) -> np.ndarray:
    """(N,) bool: box at least `min_width` wide, `min_height` high and `min_area` square pixels."""
    b = _check_boxes(boxes)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    return (w >= min_width) & (h >= min_height) & (w * h >= min_area)


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(M,) bool: crossing-number test of M points against one polygon, all edges at once (no point loop).

    Points exactly on an edge may fall either side; that is immaterial for a road region.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = check_polygon(polygon)
    a, b = poly, np.roll(poly, -1, axis=0)  # edges a -> b
    x, y = pts[:, 0:1], pts[:, 1:2]  # (M, 1) against (P,) edges
    straddles = (a[:, 1] > y) != (b[:, 1] > y)
    dy = b[:, 1] - a[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(dy == 0, 1.0, dy)
    crossings = straddles & (x < x_cross)
    return (crossings.sum(axis=1) % 2) == 1


def in_region_mask(
    boxes: np.ndarray,
    polygon: np.ndarray,
    contours: list[np.ndarray | None] | None = None,
    mode: str = "bottom_centre",
    min_inside: float = 0.5,
) -> np.ndarray:
    """(N,) bool: detection inside the road polygon.

    ``bottom_centre`` tests the box's bottom-centre point (where a vehicle meets the road); ``contour`` tests
    the fraction of contour points inside (>= `min_inside`), falling back to the box corners for detections
    without a contour.  All points of all detections go through one vectorised polygon test.
    """
    b = _check_boxes(boxes)
    if mode == "bottom_centre":
        pts = np.stack([(b[:, 0] + b[:, 2]) / 2, b[:, 3]], axis=1)
        return points_in_polygon(pts, polygon)
    if mode != "contour":
        raise FilterError(f"road-region mode must be 'bottom_centre' or 'contour', got {mode!r}")
    if contours is not None and len(contours) != len(b):
        raise FilterError(f"got {len(contours)} contours for {len(b)} boxes")
    if len(b) == 0:
        return np.zeros(0, bool)
    outlines = []
    for i in range(len(b)):
        c = None if contours is None else contours[i]
        if c is None or len(c) == 0:
            x1, y1, x2, y2 = b[i]
            c = np.array([[x1, y1], [x2, y1], [x2, y2], [x1, y2]])
        outlines.append(np.asarray(c, dtype=np.float64).reshape(-1, 2))
    counts = np.array([len(c) for c in outlines])
    owner = np.repeat(np.arange(len(b)), counts)
    inside = points_in_polygon(np.concatenate(outlines), polygon)
    frac = np.bincount(owner, weights=inside.astype(np.float64), minlength=len(b)) / counts
    return frac >= min_inside


def border_sides(boxes: np.ndarray, frame_size: tuple[int, int], margin: float = 2.0) -> np.ndarray:
    """(N,4) bool: which sides (x1, y1, x2, y2) of each box lie within `margin` pixels of (or past) the
    border of a (width, height) frame: there the frame, not the vehicle, made the box's side."""
    b = _check_boxes(boxes)
    if len(frame_size) != 2 or min(frame_size) <= 0:
        raise FilterError(f"frame_size must be (width, height) in pixels, got {frame_size}")
    W, H = frame_size
    return np.stack([b[:, 0] < margin, b[:, 1] < margin, b[:, 2] > W - 1 - margin, b[:, 3] > H - 1 - margin], axis=1)


def fully_visible_mask(boxes: np.ndarray, frame_size: tuple[int, int], margin: float = 2.0) -> np.ndarray:
    """(N,) bool: the box keeps `margin` pixels from every border of a (width, height) frame."""
    return ~border_sides(boxes, frame_size, margin).any(axis=1)


@dataclass
class FilterConfig:
    """Settings of the three filters (the road polygon is per camera and passed on its own)."""

    min_width: float = 8.0  # pixels
    min_height: float = 8.0
    min_area: float = 200.0  # square pixels of the box
    region_mode: str = "bottom_centre"  # or "contour"
    min_inside: float = 0.5  # contour mode: fraction of the outline that must lie in the road region
    border_margin: float = 2.0  # pixels a fully visible box keeps from every frame border

    def __post_init__(self) -> None:
        if self.region_mode not in ("bottom_centre", "contour"):
            raise FilterError(f"region_mode must be 'bottom_centre' or 'contour', got {self.region_mode!r}")
        if not 0.0 < self.min_inside <= 1.0:
            raise FilterError(f"min_inside must be in (0, 1], got {self.min_inside}")


def filter_detections(
    detections: list[Detection],
    frame_size: tuple[int, int],
    roi: np.ndarray | list | None = None,
    config: FilterConfig | None = None,
) -> tuple[list[Detection], np.ndarray]:
    """Drop detections that are too small or outside the road polygon `roi` (None: the whole frame).

    Returns the kept detections and, for each of them, whether it is fully visible: vehicles cut by the
    frame border are still worth tracking (the tracker keeps their ids) but their outline must not be
    measured, so that filter flags rather than drops.
    """
    cfg = config or FilterConfig()
    b = boxes_of(detections)
    keep = min_size_mask(b, cfg.min_width, cfg.min_height, cfg.min_area)
    if roi is not None:
        keep &= in_region_mask(b, check_polygon(roi), [d.contour for d in detections], cfg.region_mode, cfg.min_inside)
    visible = fully_visible_mask(b[keep], frame_size, cfg.border_margin)
    return [d for d, k in zip(detections, keep, strict=True) if k], visible
