"""The probability that two vehicles collide at a horizon: that their predicted footprints overlap.

Vehicle ``a``'s footprint at the horizon is its shape ``S_a`` (the footprint about its centre) at the
predicted centre ``c_a``, which is Gaussian; likewise ``b``.  The footprints overlap exactly when the
relative position ``d = c_b - c_a`` lies in the Minkowski sum ``S_a ⊕ (-S_b)``: a convex polygon of
at most eight sides (the two shapes' edges sorted by direction), and ``d`` is Gaussian with the sum of
the two covariances (the predictions are independent).  The probability is the Gaussian's mass over
that polygon, exact: in whitened coordinates the mass of each triangle (origin, v_i, v_i+1) is an angle
minus two Owen's T terms, and the polygon's mass is their signed sum.

Why not the danger map's cells for this: a cell's danger is the chance that both vehicles cover that
one cell.  Where predicted footprints overlap by a sliver (a car drifting into the next lane, a
glancing rear-end), no single cell is likely under both (each side's edge is uncertain by its own
sigma), so the highest cell stays near 0.25-0.5 although the bodies very likely meet somewhere along
the sliver.  The overlap probability bounds every cell's danger from above and is what "these two will
collide" means.
"""

from __future__ import annotations

import numpy as np
from scipy.special import owens_t

_TWO_PI = 2.0 * np.pi
_MIN_VAR = 1e-8  # m²: a sharp prediction is still a (very narrow) Gaussian, so whitening stays finite


def _ccw(quads: np.ndarray) -> np.ndarray:
    """``quads`` (P, V, 2) with every polygon's vertices in counter-clockwise order."""
    x, y = quads[..., 0], quads[..., 1]
    area2 = np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    return np.where((area2 < 0)[:, None, None], quads[:, ::-1], quads)


def minkowski_region(shape_a: np.ndarray, shape_b: np.ndarray) -> np.ndarray:
    """Vertices (P, Va + Vb, 2), counter-clockwise, of ``{s_a - s_b}`` for convex polygons ``shape_a`` (P, Va, 2)
    and ``shape_b`` (P, Vb, 2): the relative positions of b's centre to a's at which the two overlap.

    The sum of convex polygons is walked edge by edge: both polygons' edges (b's reflected) sorted by
    direction, from the sum of their lowest vertices.  Collinear and zero-length edges give repeated
    or collinear vertices, which are harmless.
    """
    a = _ccw(np.asarray(shape_a, dtype=np.float64))
    b = _ccw(-np.asarray(shape_b, dtype=np.float64))  # point reflection keeps the orientation
    edges = np.concatenate([np.roll(a, -1, axis=1) - a, np.roll(b, -1, axis=1) - b], axis=1)  # (P, E, 2)
    angle = np.mod(np.arctan2(edges[..., 1], edges[..., 0]), _TWO_PI)
    order = np.argsort(angle, axis=1, kind="stable")
    edges = np.take_along_axis(edges, order[..., None], axis=1)

    def lowest(poly: np.ndarray) -> np.ndarray:
        # lowest y, then lowest x: the vertex whose outgoing edge has the smallest direction in [0, 2π)
        key = np.lexsort((poly[..., 0], poly[..., 1]), axis=-1)[:, 0]
        return poly[np.arange(len(poly)), key]

    start = lowest(a) + lowest(b)
    return start[:, None, :] + np.concatenate([np.zeros_like(edges[:, :1]), np.cumsum(edges[:, :-1], axis=1)], axis=1)


def gaussian_polygon_mass(poly: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """P(X in polygon) for X ~ N(mean, cov): polygons (P, V, 2) convex or not (simple), means (P, 2), covs (P, 2, 2).

    Whitened (X = mean + L z, L the Cholesky factor) the polygon is another polygon and z is standard.
    The standard normal's mass over the triangle (0, v1, v2) is, with h the distance from the origin to
    the line v1 v2 and a_i the positions of v1, v2 along it from the foot of the perpendicular,
    ``(α2 - α1) / 2π - (T(h, a2/h) - T(h, a1/h))`` with ``α_i = atan2(a_i, h)`` and T Owen's function
    (``T(h, tan α) = 1/2π ∫_0^α exp(-h² / 2cos²θ) dθ``); signed by the triangle's orientation and summed
    over the edges, the polygon's.
    """
    poly = np.asarray(poly, dtype=np.float64)
    mean = np.asarray(mean, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if poly.ndim != 3 or poly.shape[2] != 2 or mean.shape != (len(poly), 2) or cov.shape != (len(poly), 2, 2):
        raise ValueError(
            "gaussian_polygon_mass: expected polygons (P, V, 2), means (P, 2) and covariances (P, 2, 2),"
            f" got {poly.shape}, {mean.shape} and {cov.shape}"
        )
    if len(poly) == 0:
        return np.zeros(0)
    # Whitening by the 2x2 Cholesky factor, written out (np.linalg per pair costs more than the rest).
    sxx = np.maximum(cov[:, 0, 0], _MIN_VAR)
    sxy = 0.5 * (cov[:, 0, 1] + cov[:, 1, 0])
    l11 = np.sqrt(sxx)
    l21 = sxy / l11
    l22 = np.sqrt(np.maximum(cov[:, 1, 1] - l21 * l21, _MIN_VAR))
    rel = poly - mean[:, None, :]
    zx = rel[..., 0] / l11[:, None]
    zy = (rel[..., 1] - l21[:, None] * zx) / l22[:, None]
    x1, y1 = zx, zy
    x2, y2 = np.roll(zx, -1, axis=1), np.roll(zy, -1, axis=1)
    ex, ey = x2 - x1, y2 - y1
    length = np.hypot(ex, ey)
    ok = length > 1e-12
    length = np.where(ok, length, 1.0)
    tx, ty = ex / length, ey / length
    cross = x1 * y2 - x2 * y1  # = signed distance of the line from the origin x edge length
    h = np.abs(x1 * ty - y1 * tx)
    a1, a2 = x1 * tx + y1 * ty, x2 * tx + y2 * ty
    ok &= h > 1e-12  # an edge on a line through the origin spans no angle
    hs = np.where(ok, h, 1.0)
    wedge = (np.arctan2(a2, hs) - np.arctan2(a1, hs)) / _TWO_PI - (owens_t(hs, a2 / hs) - owens_t(hs, a1 / hs))
    tri = np.where(ok, np.sign(cross) * np.abs(wedge), 0.0)
    return np.clip(np.abs(tri.sum(axis=1)), 0.0, 1.0)


def collision_probability(
    shape_a: np.ndarray,
    shape_b: np.ndarray,
    mean_a: np.ndarray,
    mean_b: np.ndarray,
    cov_a: np.ndarray,
    cov_b: np.ndarray,
) -> np.ndarray:
    """P(footprints overlap) (P,) for footprint shapes about their centres ``shape_a``, ``shape_b`` (P, 4, 2) at
    independent Gaussian centres (means (P, 2), covariances (P, 2, 2))."""
    region = minkowski_region(shape_a, shape_b)
    return gaussian_polygon_mass(region, np.asarray(mean_b) - np.asarray(mean_a), np.asarray(cov_a) + np.asarray(cov_b))
