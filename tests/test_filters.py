"""The paper's three detection filters: minimum size, inside the road region, fully visible."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.detect.base import box_contour
from service.detect.filters import (
    FilterConfig,
    FilterError,
    border_sides,
    filter_detections,
    fully_visible_mask,
    in_region_mask,
    min_size_mask,
    points_in_polygon,
)
from service.types import Detection

# a road trapezoid in a 640 x 360 frame, narrowing towards the horizon
ROAD = np.array([[100, 350], [600, 350], [400, 100], [250, 100]], float)


def det(box: list[float], contour: np.ndarray | None = None) -> Detection:
    b = np.asarray(box, float)
    return Detection(box=b, score=0.9, cls="car", contour=box_contour(b) if contour is None else contour)


def test_min_size() -> None:
    boxes = np.array([[0, 0, 20, 20], [0, 0, 5, 40], [0, 0, 40, 5], [0, 0, 12, 12]], float)
    assert min_size_mask(boxes, 8, 8, 200).tolist() == [True, False, False, False]  # 144 px < 200
    assert min_size_mask(boxes, 8, 8, 100).tolist() == [True, False, False, True]
    assert min_size_mask(np.zeros((0, 4))).tolist() == []


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 640), st.floats(0, 360)), min_size=1, max_size=40))
def test_points_in_polygon_matches_opencv(points: list[tuple[float, float]]) -> None:
    pts = np.array(points)
    got = points_in_polygon(pts, ROAD)
    contour = ROAD.astype(np.float32).reshape(-1, 1, 2)
    for p, g in zip(pts, got, strict=True):
        d = cv2.pointPolygonTest(contour, (float(p[0]), float(p[1])), True)
        if abs(d) > 1e-6:  # on the edge either answer is fine
            assert g == (d > 0)


def test_region_by_bottom_centre() -> None:
    boxes = np.array(
        [
            [300, 200, 360, 260],  # bottom centre (330, 260): on the road
            [20, 200, 80, 260],  # left of the road
            [380, 40, 420, 90],  # above the road's far end: bottom centre (400, 90)
            [200, 290, 260, 349],  # near edge, inside
            [560, 300, 660, 349],  # partly outside, bottom centre (610, 349) outside the right edge
        ],
        float,
    )
    assert in_region_mask(boxes, ROAD).tolist() == [True, False, False, True, False]


def test_region_by_contour_fraction() -> None:
    # a box straddling the left road edge: its bottom centre is inside, most of its outline is not
    box = np.array([[60, 250, 200, 330]], float)
    assert in_region_mask(box, ROAD).tolist() == [True]
    frac_inside = points_in_polygon(np.array([[60, 250], [200, 250], [200, 330], [60, 330]]), ROAD).mean()
    assert frac_inside == 0.5
    # a dense outline: the fraction of contour points inside decides
    xs = np.linspace(60, 200, 141)
    ring = np.concatenate([np.stack([xs, np.full_like(xs, 250)], 1), np.stack([xs, np.full_like(xs, 330)], 1)])
    inside = points_in_polygon(ring, ROAD).mean()
    assert 0.3 < inside < 0.8
    assert in_region_mask(box, ROAD, [ring], mode="contour", min_inside=inside - 0.01).tolist() == [True]
    assert in_region_mask(box, ROAD, [ring], mode="contour", min_inside=inside + 0.01).tolist() == [False]
    # no contour: the box corners stand in
    assert in_region_mask(box, ROAD, [None], mode="contour", min_inside=0.5).tolist() == [True]
    assert in_region_mask(box, ROAD, [None], mode="contour", min_inside=0.75).tolist() == [False]


def test_fully_visible() -> None:
    boxes = np.array([[10, 10, 100, 100], [0, 10, 100, 100], [10, 10, 639, 100], [10, 10, 636, 357]], float)
    assert fully_visible_mask(boxes, (640, 360), margin=2).tolist() == [True, False, False, True]
    assert fully_visible_mask(boxes, (640, 360), margin=5).tolist() == [True, False, False, False]


def test_border_sides_say_which_sides_the_frame_made() -> None:
    boxes = np.array([[10, 10, 100, 100], [0, 10, 100, 359], [10, 0, 639, 100], [-4, -4, 700, 400]], float)
    assert border_sides(boxes, (640, 360), margin=2).tolist() == [
        [False, False, False, False],
        [True, False, False, True],  # left and bottom
        [False, True, True, False],  # top and right
        [True, True, True, True],  # (beyond the frame counts as at its border)
    ]
    assert border_sides(np.zeros((0, 4)), (640, 360)).shape == (0, 4)


def test_filter_detections_drops_small_and_off_road_and_flags_cut_ones() -> None:
    dets = [
        det([300, 200, 360, 260]),  # kept, fully visible
        det([300, 200, 305, 205]),  # too small
        det([20, 200, 80, 260]),  # off the road
        det([150, 300, 260, 349]),  # on the road, 1 px from the bottom border: kept, not fully visible
    ]
    frame = (640, 351)
    kept, visible = filter_detections(dets, frame, ROAD.tolist(), FilterConfig())
    assert [d.box.tolist() for d in kept] == [[300, 200, 360, 260], [150, 300, 260, 349]]
    assert visible.tolist() == [True, False]
    kept, visible = filter_detections(dets, frame, None, None)  # no road polygon: the whole frame
    assert len(kept) == 3 and visible.tolist() == [True, True, False]
    kept, visible = filter_detections([], (640, 360), ROAD, None)
    assert kept == [] and visible.shape == (0,)


def test_bad_filter_input() -> None:
    with pytest.raises(FilterError, match="at least 3"):
        filter_detections([det([0, 0, 10, 10])], (640, 360), [[0, 0], [1, 1]])
    with pytest.raises(FilterError, match=r"\(N, 4\)"):
        min_size_mask(np.zeros((3, 3)))
    with pytest.raises(FilterError, match="region_mode"):
        FilterConfig(region_mode="centre")
    with pytest.raises(FilterError, match="frame_size"):
        fully_visible_mask(np.zeros((1, 4)), (0, 360))
