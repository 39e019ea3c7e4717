"""Footprint gaps: minimum distance between quadrangles, all pairs at once (DESIGN.md 6).

Zero where two footprints touch or overlap; otherwise the minimum of the 32 vertex-to-edge
distances (the paper's lemma: the closest pair of points has a vertex among them).
"""

from __future__ import annotations

import numpy as np


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments ab; all (..., 2), broadcast."""
    ab = b - a
    denom = np.einsum("...k,...k->...", ab, ab)
    t = np.einsum("...k,...k->...", p - a, ab) / np.where(denom > 0, denom, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _inside(points: np.ndarray, polys: np.ndarray) -> np.ndarray:
    """Even-odd test of points (..., P, 2) against polygons (..., 4, 2) -> (..., P)."""
    a = polys[..., None, :, :]  # (..., 1, 4, 2)
    b = np.roll(polys, -1, axis=-2)[..., None, :, :]
    p = points[..., :, None, :]  # (..., P, 1, 2)
    ay, by, py = a[..., 1], b[..., 1], p[..., 1]
    straddle = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[..., 0] + (py - ay) * (b[..., 0] - a[..., 0]) / (by - ay)
    hits = straddle & (p[..., 0] < x_at)
    return (np.count_nonzero(hits, axis=-1) % 2) == 1


def _edges_cross(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether any edge of q1 (..., 4, 2) meets any edge of q2 (touching counts)."""
    a = q1[..., :, None, :]
    b = np.roll(q1, -1, axis=-2)[..., :, None, :]
    c = q2[..., None, :, :]
    d = np.roll(q2, -1, axis=-2)[..., None, :, :]
    d1, d2 = _cross(c, d, a), _cross(c, d, b)
    d3, d4 = _cross(a, b, c), _cross(a, b, d)
    proper = (d1 * d2 <= 0) & (d3 * d4 <= 0)
    # Collinear edges satisfy the sign test without overlapping; require bounding-box overlap.
    lo1, hi1 = np.minimum(a, b), np.maximum(a, b)
    lo2, hi2 = np.minimum(c, d), np.maximum(c, d)
    boxes = np.all((lo1 <= hi2) & (lo2 <= hi1), axis=-1)
    return np.any(proper & boxes, axis=(-2, -1))


def quad_distance(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Minimum distance between quadrangles q1, q2 (..., 4, 2), broadcast."""
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    q1, q2 = np.broadcast_arrays(q1, q2)
    e2a, e2b = q2, np.roll(q2, -1, axis=-2)
    e1a, e1b = q1, np.roll(q1, -1, axis=-2)
    # vertices of q1 against edges of q2 and vice versa: (..., 4 vertices, 4 edges)
    d12 = _point_segment_distance(q1[..., :, None, :], e2a[..., None, :, :], e2b[..., None, :, :])
    d21 = _point_segment_distance(q2[..., :, None, :], e1a[..., None, :, :], e1b[..., None, :, :])
    dist = np.minimum(d12.min(axis=(-2, -1)), d21.min(axis=(-2, -1)))
    touching = _edges_cross(q1, q2) | _inside(q1[..., :1, :], q2)[..., 0] | _inside(q2[..., :1, :], q1)[..., 0]
    return np.where(touching, 0.0, dist)


def pairwise_gaps(footprints: np.ndarray) -> np.ndarray:
    """(N, N) gaps in the footprints' units between all N quadrangles (N, 4, 2).

    Symmetric with a zero diagonal; computed over the upper triangle only.
    """
    fp = np.asarray(footprints, dtype=np.float64).reshape(-1, 4, 2)
    n = len(fp)
    out = np.zeros((n, n))
    if n < 2:
        return out
    i, j = np.triu_indices(n, k=1)
    d = quad_distance(fp[i], fp[j])
    out[i, j] = d
    out[j, i] = d
    return out
