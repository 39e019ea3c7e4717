"""The renderer's polygons cover exactly the share of each pixel that the geometry does, so the truth's
boxes and the video's silhouettes agree to a small fraction of a pixel."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.synth.render import SUPERSAMPLE, composite_polygons, darken_polygons, inset_convex


def rotated_rect(cx: float, cy: float, w: float, h: float, ang: float) -> np.ndarray:
    c, s = np.cos(ang), np.sin(ang)
    local = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2.0
    return local @ np.array([[c, s], [-s, c]]) + (cx, cy)


def polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def test_painted_area_is_the_polygons_area() -> None:
    rng = np.random.default_rng(3)
    excess = []
    for _ in range(60):
        w, h = rng.uniform(2.0, 40.0, 2)
        poly = rotated_rect(*rng.uniform(30.0, 34.0, 2), w, h, rng.uniform(0, np.pi))
        img = np.zeros((64, 64, 3), np.uint8)
        composite_polygons(img, [poly], [(255, 255, 255)])
        painted = img[..., 0].astype(float).sum() / 255.0
        # Each edge lands on the canvas's 1/SUPERSAMPLE pixel grid: a few hundredths of a pixel either way,
        # nothing on average (OpenCV's anti-aliased fill: +0.6 px all round).
        excess.append((painted - polygon_area(poly)) / (2 * (w + h)))
    assert np.max(np.abs(excess)) < 0.08
    assert abs(np.mean(excess)) < 0.02


def test_an_edge_crosses_half_cover_where_the_geometry_puts_it() -> None:
    for edge in (10.0, 10.3, 10.5, 10.8):
        img = np.zeros((20, 40, 3), np.uint8)
        composite_polygons(img, [np.array([[edge, 2.0], [30.0, 2.0], [30.0, 18.0], [edge, 18.0]])], [(255, 255, 255)])
        row = img[10, :, 0].astype(float) / 255.0
        # pixel i covers [i - 0.5, i + 0.5]: its cover is the part right of the edge
        expected = np.clip(np.arange(40) + 0.5 - edge, 0.0, 1.0)
        np.testing.assert_allclose(row[:20], expected[:20], atol=1.0 / SUPERSAMPLE + 0.01)
        # OpenCV's own anti-aliased fill reaches more than half a pixel further out
        aa = np.zeros((20, 40), np.uint8)
        q = np.round(np.array([[edge, 2.0], [30.0, 2.0], [30.0, 18.0], [edge, 18.0]]) * 16).astype(np.int32)
        cv2.fillConvexPoly(aa, q, 255, cv2.LINE_AA, 4)
        assert aa[10].astype(float).sum() / 255.0 - row.sum() > 0.5


def test_later_polygons_paint_over_earlier_and_blend_with_the_background() -> None:
    img = np.full((30, 30, 3), 100, np.uint8)
    big = np.array([[5.0, 5.0], [25.0, 5.0], [25.0, 25.0], [5.0, 25.0]])
    small = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]])
    composite_polygons(img, [big, small], [(200, 200, 200), (0, 0, 250)])
    assert tuple(img[15, 15]) == (0, 0, 250)
    assert tuple(img[7, 7]) == (200, 200, 200)
    assert tuple(img[1, 1]) == (100, 100, 100)
    # half covered: half way between the road's colour and the polygon's
    half = np.full((10, 10, 3), 100, np.uint8)
    composite_polygons(half, [np.array([[5.0, -1.0], [12.0, -1.0], [12.0, 12.0], [5.0, 12.0]])], [(200, 200, 200)])
    assert int(half[5, 5, 0]) == pytest.approx(150, abs=2)
    assert half[5, 4, 0] == 100 and half[5, 6, 0] == 200


def test_darkening_scales_by_the_share_covered() -> None:
    img = np.full((40, 40, 3), 200, np.uint8)
    poly = rotated_rect(20.0, 20.0, 14.0, 9.0, 0.4)
    darken_polygons(img, [poly], [100])
    lost = (200.0 - img[..., 0].astype(float)).sum() / (200.0 * 100.0 / 255.0)
    assert lost == pytest.approx(polygon_area(poly), rel=0.03)
    assert img[20, 20, 0] == pytest.approx(200 * 155 / 255, abs=1)


def test_off_frame_and_empty_input_change_nothing() -> None:
    img = np.full((10, 10, 3), 7, np.uint8)
    composite_polygons(img, [], [])
    composite_polygons(img, [np.array([[20.0, 20.0], [30.0, 20.0], [25.0, 30.0]])], [(255, 0, 0)])
    darken_polygons(img, [np.array([[-30.0, -30.0], [-20.0, -30.0], [-25.0, -20.0]])], [100])
    assert np.all(img == 7)


def test_inset_convex_moves_every_edge_in_either_winding() -> None:
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    np.testing.assert_allclose(inset_convex(sq[None], 1.0)[0], [[1, 1], [9, 1], [9, 9], [1, 9]])
    np.testing.assert_allclose(inset_convex(sq[None, ::-1], 1.0)[0], [[1, 9], [9, 9], [9, 1], [1, 1]])
    tri = np.array([[0.0, 0.0], [12.0, 0.0], [0.0, 9.0]])
    moved = inset_convex(tri[None], 0.5)[0]
    assert polygon_area(moved) < polygon_area(tri)
    # each moved edge is parallel to its original, 0.5 inside
    for i in range(3):
        a, b = tri[i], tri[(i + 1) % 3]
        n = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
        assert abs(float(n @ (moved[i] - a))) == pytest.approx(0.5, abs=1e-9)
    # a batch at once, and polygons too thin to move in stay as they are
    batch = inset_convex(np.stack([sq, sq * 0.1]), 1.0)
    np.testing.assert_allclose(batch[0], inset_convex(sq[None], 1.0)[0])
    np.testing.assert_allclose(batch[1], sq * 0.1)
    np.testing.assert_allclose(
        inset_convex(np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]]), 0.1)[0], [[0, 0], [1, 0], [2, 0]]
    )
