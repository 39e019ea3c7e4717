"""Footprint gaps: minimum distance between quadrangles, all pairs at once (DESIGN.md 6).

Zero where two footprints touch or overlap; otherwise the minimum of the 32 vertex-to-edge
distances (the paper's lemma: the closest pair of points has a vertex among them).
"""

from __future__ import annotations

import threading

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
    b = polys[..., _NEXT, :][..., None, :, :]  # each corner's successor (a roll by -1)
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


def _touching(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether quadrangles q1[p] and q2[p] (P, 4, 2) meet: an edge crossing or containment.

    Same answer as `_edges_cross` plus the two `_inside` tests, with the orientation of
    every vertex against every edge computed once (fewer, larger array operations).
    """
    e1 = q1[:, _NEXT] - q1  # successors by index: the same as rolling by -1, cheaper
    e2 = q2[:, _NEXT] - q2
    r = q2[:, None, :, :] - q1[:, :, None, :]  # r[p, k, m] = q2_m - q1_k
    o1 = e1[:, :, None, 0] * r[..., 1] - e1[:, :, None, 1] * r[..., 0]  # q2_m against edge k of q1
    o2 = e2[:, None, :, 1] * r[..., 0] - e2[:, None, :, 0] * r[..., 1]  # q1_k against edge m of q2
    # edge k of q1 vs edge l of q2: q2_l, q2_l+1 on opposite sides of k and q1_k, q1_k+1 of l
    o1n = o1[:, :, _NEXT]
    s1 = o1 * o1n  # (P, k, l)
    s2 = o2 * o2[:, _NEXT]  # (P, k, l)
    hit = (s1 <= 0) & (s2 <= 0)
    flat = (o1 == 0) & (o1n == 0)  # collinear edges: need overlapping extents
    if np.any(flat & hit):
        a, b = q1[:, :, None, :], q1[:, _NEXT][:, :, None, :]
        c, d = q2[:, None, :, :], q2[:, _NEXT][:, None, :, :]
        boxes = np.all((np.minimum(a, b) <= np.maximum(c, d)) & (np.minimum(c, d) <= np.maximum(a, b)), axis=-1)
        hit &= ~flat | boxes
    return np.any(hit, axis=(1, 2)) | _inside(q1[:, :1, :], q2)[:, 0] | _inside(q2[:, :1, :], q1)[:, 0]


def quads_touch(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether quadrangles q1[p] and q2[p] (P, 4, 2) touch or overlap: ``quad_distance(q1, q2) == 0``, cheaper."""
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    if q1.shape != q2.shape or q1.ndim != 3 or q1.shape[1:] != (4, 2):
        raise ValueError(f"quads_touch: expected two (P, 4, 2) arrays of quadrangles, got {q1.shape} and {q2.shape}")
    return _touching(q1, q2)


def pair_gaps(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Gaps (P,) between quadrangles q1[p] and q2[p] (P, 4, 2): `quad_distance` for a list of pairs, cheaper.

    The 32 vertex-to-edge distances squared in a few (P, 4, 4) passes, and the touching test only for
    the pairs whose bounding boxes overlap (no other pair can touch).
    """
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    if q1.shape != q2.shape or q1.ndim != 3 or q1.shape[1:] != (4, 2):
        raise ValueError(f"pair_gaps: expected two (P, 4, 2) arrays of quadrangles, got {q1.shape} and {q2.shape}")

    # Both directions (q1's vertices to q2's edges and back) in one batch: the rows are independent.
    qq = np.concatenate([q1, q2])
    both = _vertex_edge2(qq, np.concatenate([q2, q1]))
    p = len(q1)
    out = np.sqrt(np.minimum(both[:p], both[p:]))
    lo, hi = qq.min(axis=1), qq.max(axis=1)  # boxes of q1 (first p rows) and q2
    lo1, hi1, lo2, hi2 = lo[:p], hi[:p], lo[p:], hi[p:]
    box = np.nonzero(
        (lo1[:, 0] <= hi2[:, 0]) & (lo2[:, 0] <= hi1[:, 0]) & (lo1[:, 1] <= hi2[:, 1]) & (lo2[:, 1] <= hi1[:, 1])
    )[0]
    if len(box):
        out[box[_touching(q1[box], q2[box])]] = 0.0
    return out


def _vertex_edge2(v: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Smallest squared distance from the 4 vertices of v[p] to the 4 edges of q[p] (P, 4, 2) -> (P,).

    On x and y apart, [P, vertex, edge]: the products and sums of the 2-vector formulation
    (d·ab / |ab|², clipped, then |d - t·ab|²) in the same order, without reducing length-2 axes.
    """
    ax, ay = q[:, :, 0], q[:, :, 1]  # edge starts (P, 4)
    abx, aby = ax[:, _NEXT] - ax, ay[:, _NEXT] - ay
    len2 = abx * abx + aby * aby
    len2 = np.where(len2 > 0, len2, 1.0)[:, None, :]  # a point edge: t = 0
    abx, aby = abx[:, None, :], aby[:, None, :]
    dx = v[:, :, 0, None] - ax[:, None, :]  # (P, 4 vertices, 4 edges)
    dy = v[:, :, 1, None] - ay[:, None, :]
    t = np.minimum(np.maximum((dx * abx + dy * aby) / len2, 0.0), 1.0)
    rx, ry = dx - t * abx, dy - t * aby
    return (rx * rx + ry * ry).min(axis=(1, 2))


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


_LOCAL = threading.local()


_WORKSPACE_MAX = 512  # keep at most 4 x 512 x 512 doubles (8 MiB) per thread: 128 vehicles


def _workspace(m: int) -> np.ndarray:
    """Four (m, m) float64 scratch arrays for this thread, reused between calls."""
    if m > _WORKSPACE_MAX:
        return np.empty((4, m, m))
    ws = getattr(_LOCAL, "ws", None)
    if ws is None or ws.size < 4 * m * m:  # grows to the largest batch seen (50 vehicles: 1.3 MB)
        ws = _LOCAL.ws = np.empty(4 * m * m)
    return ws[: 4 * m * m].reshape(4, m, m)


_NEXT = [1, 2, 3, 0]  # each vertex's successor: edge k runs from vertex k to _NEXT[k]


def _as_quads(footprints: np.ndarray) -> np.ndarray:
    fp = np.asarray(footprints, dtype=np.float64)
    if fp.size == 0:
        return fp.reshape(0, 4, 2)
    if fp.size % 8 or (fp.ndim >= 2 and fp.shape[-1] != 2):
        raise ValueError(f"footprints must have shape (N, 4, 2) (N quadrangles of 4 road points), got {fp.shape}")
    return fp.reshape(-1, 4, 2)


def pairwise_gaps(footprints: np.ndarray) -> np.ndarray:
    """(N, N) gaps in the footprints' units between all N quadrangles (N, 4, 2).

    Symmetric with a zero diagonal; a footprint with NaN coordinates has NaN gaps.  Exact:
    the 32 vertex-to-edge candidates for every pair come from one dense (4N, 4N)
    point-to-segment table (all vertices against all edges, squared, no per-pair
    temporaries); the intersection test, the only other thing a gap needs, runs only for
    pairs whose bounding boxes overlap, since others cannot touch.
    """
    fp = _as_quads(footprints)
    n = len(fp)
    if n < 2:
        return np.zeros((n, n))
    # Vertex-major order (index k * n + i for vertex k of quad i) so that the 16 candidates of
    # a pair sit in 16 contiguous (n, n) blocks: the minimum is 15 elementwise passes.
    a = fp.transpose(1, 0, 2).reshape(-1, 2)  # vertices, which are also the edges' start points
    ab = fp[:, _NEXT].transpose(1, 0, 2).reshape(-1, 2) - a
    ax, ay = a[:, 0], a[:, 1]
    len2 = np.einsum("ek,ek->e", ab, ab)
    inv = np.divide(1.0, len2, out=np.zeros_like(len2), where=len2 > 0)  # a point edge: t = 0
    abx, aby = ab[:, 0], ab[:, 1]
    abx_n, aby_n = abx * inv, aby * inv
    # dx[p, e] = vertex p - start of edge e.  Every pass writes into a per-thread workspace:
    # fresh (4N, 4N) arrays are large enough to be mapped from the OS, and faulting their
    # pages in on each call cost more than the arithmetic.
    m = 4 * n
    dx, dy, t, tmp = _workspace(m)
    np.subtract(ax[:, None], ax[None, :], out=dx)
    np.subtract(ay[:, None], ay[None, :], out=dy)
    np.multiply(dx, abx_n, out=t)
    np.multiply(dy, aby_n, out=tmp)
    t += tmp
    np.clip(t, 0.0, 1.0, out=t)
    np.multiply(t, abx, out=tmp)
    dx -= tmp
    np.multiply(t, aby, out=tmp)
    dy -= tmp
    dx *= dx
    dy *= dy
    dx += dy
    # (vertex k, quad i, edge e, quad j) -> min over k and e: vertices of i to edges of j.
    b = dx.reshape(4, n, 4, n)
    m = np.minimum(np.minimum(b[:, :, 0], b[:, :, 1]), np.minimum(b[:, :, 2], b[:, :, 3]))
    d2 = np.minimum(np.minimum(m[0], m[1]), np.minimum(m[2], m[3]))
    np.minimum(d2, d2.T, out=d2)
    out = np.sqrt(d2)
    # Intersections (zero gap) are only possible between overlapping bounding boxes.
    lo, hi = fp.min(axis=1), fp.max(axis=1)
    overlap = (lo[:, None, 0] <= hi[None, :, 0]) & (lo[None, :, 0] <= hi[:, None, 0])
    overlap &= (lo[:, None, 1] <= hi[None, :, 1]) & (lo[None, :, 1] <= hi[:, None, 1])
    i, j = np.nonzero(np.triu(overlap, k=1))
    if len(i):
        q1, q2 = fp[i], fp[j]
        touching = _touching(q1, q2)
        out[i[touching], j[touching]] = 0.0
        out[j[touching], i[touching]] = 0.0
    np.fill_diagonal(out, 0.0)
    return out
