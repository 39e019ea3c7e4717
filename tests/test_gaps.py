"""Footprint gaps against an independent brute-force reference."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.gaps import pairwise_gaps, quad_distance, quads_touch


def _orient(a, b, c) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_segment(a, b, p) -> bool:
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def _segments_meet(a, b, c, d) -> bool:
    o1, o2, o3, o4 = _orient(a, b, c), _orient(a, b, d), _orient(c, d, a), _orient(c, d, b)
    if ((o1 > 0 and o2 < 0) or (o1 < 0 and o2 > 0)) and ((o3 > 0 and o4 < 0) or (o3 < 0 and o4 > 0)):
        return True
    return (
        (o1 == 0 and _on_segment(a, b, c))
        or (o2 == 0 and _on_segment(a, b, d))
        or (o3 == 0 and _on_segment(c, d, a))
        or (o4 == 0 and _on_segment(c, d, b))
    )


def _point_segment(p, a, b) -> float:
    ab = (b[0] - a[0], b[1] - a[1])
    l2 = ab[0] ** 2 + ab[1] ** 2
    t = 0.0 if l2 == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / l2))
    return math.hypot(p[0] - a[0] - t * ab[0], p[1] - a[1] - t * ab[1])


def reference_gap(q1: np.ndarray, q2: np.ndarray) -> float:
    """Scalar reference: zero if any two edges meet or one polygon holds the other (OpenCV's
    point-in-polygon test), else the minimum exact segment-to-segment distance over the 16
    edge pairs (which does not rely on the paper's lemma)."""
    e1 = [(tuple(q1[k]), tuple(q1[(k + 1) % 4])) for k in range(4)]
    e2 = [(tuple(q2[k]), tuple(q2[(k + 1) % 4])) for k in range(4)]
    if any(_segments_meet(a, b, c, d) for a, b in e1 for c, d in e2):
        return 0.0
    c1, c2 = q1.astype(np.float32).reshape(-1, 1, 2), q2.astype(np.float32).reshape(-1, 1, 2)
    if cv2.pointPolygonTest(c2, tuple(map(float, q1[0])), False) >= 0:
        return 0.0
    if cv2.pointPolygonTest(c1, tuple(map(float, q2[0])), False) >= 0:
        return 0.0
    best = math.inf
    for a, b in e1:
        for c, d in e2:
            best = min(best, _point_segment(a, c, d), _point_segment(b, c, d))
            best = min(best, _point_segment(c, a, b), _point_segment(d, a, b))
    return best


def random_quads(rng: np.random.Generator, n: int, spread: float, convex: bool) -> np.ndarray:
    """Simple quadrangles: four points sorted by angle around a centre (star-shaped)."""
    centres = rng.uniform(0, spread, (n, 2))
    ang = np.sort(rng.uniform(0, 2 * np.pi, (n, 4)), axis=1)
    # On an ellipse (equal radii) always convex; with random radii often not.
    radius = rng.uniform(0.5, 3.0, (n, 1)) * np.ones((1, 4)) if convex else rng.uniform(0.2, 3.0, (n, 4))
    pts = np.stack([np.cos(ang), np.sin(ang)], axis=2) * radius[..., None] * [1.0, 0.5]
    theta = rng.uniform(0, np.pi, n)
    rot = np.stack([np.stack([np.cos(theta), -np.sin(theta)], -1), np.stack([np.sin(theta), np.cos(theta)], -1)], 1)
    return centres[:, None, :] + pts @ rot.transpose(0, 2, 1)


def sample_boundary(q: np.ndarray, per_edge: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None, None]
    return (q + t * (np.roll(q, -1, axis=0) - q)).reshape(-1, 2)


def rectangle(cx: float, cy: float, length: float = 4.5, width: float = 1.8) -> np.ndarray:
    return np.array([[-length, -width], [length, -width], [length, width], [-length, width]]) / 2 + [cx, cy]


@pytest.mark.parametrize("convex", [True, False])
def test_pairwise_gaps_equal_the_brute_force_reference(convex: bool) -> None:
    rng = np.random.default_rng(7 + convex)
    fp = random_quads(rng, 32, spread=12.0, convex=convex)
    gaps = pairwise_gaps(fp)
    ref = np.array([[reference_gap(a, b) if i != j else 0.0 for j, b in enumerate(fp)] for i, a in enumerate(fp)])
    upper = ref[np.triu_indices(len(fp), 1)]
    assert np.count_nonzero(upper == 0) >= 15 and np.count_nonzero(upper > 0) >= 300  # both kinds tested
    np.testing.assert_allclose(gaps, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(gaps, gaps.T)
    np.testing.assert_array_equal(np.diag(gaps), 0.0)
    # Dense sampling of both boundaries: never closer than the gap, and close to it.
    for a, b in zip(*np.nonzero(np.triu(ref > 0)), strict=True):
        if (a + b) % 41 == 0:  # a spread-out sample of the separated pairs
            sa, sb = sample_boundary(fp[a], 200), sample_boundary(fp[b], 200)  # edges <= 6 m: 3 cm apart
            d = np.sqrt(((sa[:, None, :] - sb[None, :, :]) ** 2).sum(-1)).min()
            assert gaps[a, b] - 1e-12 <= d <= gaps[a, b] + 0.03
    # The one-pair function agrees with the all-pairs one.
    i, j = np.triu_indices(len(fp), 1)
    np.testing.assert_allclose(quad_distance(fp[i], fp[j]), gaps[i, j], rtol=0, atol=1e-9)


def test_touching_and_overlapping_footprints_have_zero_gap() -> None:
    a = rectangle(0.0, 0.0)
    cases = {
        "shared edge": rectangle(4.5, 0.0),
        "vertex on edge": np.array([[0.0, 0.9], [0.5, 1.4], [0.0, 1.9], [-0.5, 1.4]]),
        "corner to corner": rectangle(4.5, 1.8),
        "overlap": rectangle(2.0, 0.5),
        "crossing, no vertex inside": np.array([[-3.0, -0.2], [3.0, -0.2], [3.0, 0.2], [-3.0, 0.2]]) @ [[0, 1], [1, 0]],
        "inside": rectangle(0.0, 0.0, 1.0, 0.5),
        "outside holding": rectangle(0.0, 0.0, 20.0, 10.0),
        "identical": a.copy(),
    }
    fp = np.stack([a, *cases.values()])
    gaps = pairwise_gaps(fp)
    for k, name in enumerate(cases, start=1):
        assert gaps[0, k] == 0.0, name
        assert gaps[k, 0] == 0.0, name
        assert quad_distance(a, fp[k]) == 0.0, name


def test_known_gaps_between_vehicles() -> None:
    a = rectangle(0.0, 0.0)
    behind = rectangle(-4.5 - 2.0, 0.0)  # 2 m behind, same lane
    beside = rectangle(1.0, 1.8 + 0.75)  # 0.75 m to the side
    diagonal = rectangle(4.5 + 3.0, 1.8 + 4.0)  # corners 3 m and 4 m apart: 5 m
    gaps = pairwise_gaps(np.stack([a, behind, beside, diagonal]))
    np.testing.assert_allclose(gaps[0, 1:], [2.0, 0.75, 5.0], atol=1e-12)


def test_gaps_are_independent_of_vertex_order_and_shift() -> None:
    rng = np.random.default_rng(3)
    fp = random_quads(rng, 30, spread=40.0, convex=True)
    gaps = pairwise_gaps(fp)
    rolled = np.roll(fp[:, ::-1], 1, axis=1)  # other winding, other first vertex
    np.testing.assert_allclose(pairwise_gaps(rolled), gaps, atol=1e-9)
    np.testing.assert_allclose(pairwise_gaps(fp + [1000.0, -250.0]), gaps, atol=1e-9)
    perm = rng.permutation(len(fp))
    np.testing.assert_allclose(pairwise_gaps(fp[perm]), gaps[np.ix_(perm, perm)], atol=1e-12)


def test_small_and_bad_inputs() -> None:
    assert pairwise_gaps(np.zeros((0, 4, 2))).shape == (0, 0)
    np.testing.assert_array_equal(pairwise_gaps(rectangle(0, 0)[None]), [[0.0]])
    with pytest.raises(ValueError, match=r"\(N, 4, 2\)"):
        pairwise_gaps(np.zeros((3, 3, 2)))
    with pytest.raises(ValueError, match=r"\(N, 4, 2\)"):
        pairwise_gaps(np.zeros((2, 4, 3)))
    assert pairwise_gaps([]).shape == (0, 0)
    # An unknown footprint (NaN) has unknown gaps, and spoils no other pair.
    fp = np.stack([rectangle(0, 0), rectangle(10, 0), np.full((4, 2), np.nan)])
    g = pairwise_gaps(fp)
    assert np.all(np.isnan(g[2, :2])) and np.all(np.isnan(g[:2, 2]))
    np.testing.assert_allclose(g[:2, :2], [[0.0, 5.5], [5.5, 0.0]])


def test_quads_touch_is_quad_distance_zero():
    # Random boxes of every orientation, near each other (many touch, many do not), plus exact corner
    # and edge contacts: the cheap test answers exactly where the distance is zero.
    rng = np.random.default_rng(3)
    n = 400
    base = np.array([[-2.0, -0.9], [2.0, -0.9], [2.0, 0.9], [-2.0, 0.9]])

    def boxes(centres: np.ndarray, angles: np.ndarray) -> np.ndarray:
        c, s = np.cos(angles), np.sin(angles)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)
        return base[None] @ rot.transpose(0, 2, 1) + centres[:, None, :]

    q1 = boxes(rng.uniform(-3, 3, (n, 2)), rng.uniform(0, np.pi, n))
    q2 = boxes(rng.uniform(-3, 3, (n, 2)), rng.uniform(0, np.pi, n))
    # corner on corner and edge on edge, exactly
    q1[0], q2[0] = base, base + np.array([4.0, 1.8])
    q1[1], q2[1] = base, base + np.array([0.0, 1.8])
    touch = quads_touch(q1, q2)
    np.testing.assert_array_equal(touch, quad_distance(q1, q2) == 0.0)
    assert touch[0] and touch[1] and 0 < touch.sum() < n
    with pytest.raises(ValueError, match=r"\(P, 4, 2\)"):
        quads_touch(q1[:, :3], q2[:, :3])
