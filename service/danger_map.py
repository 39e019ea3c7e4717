"""The danger map (DESIGN.md step 6, the paper's "danger recognition"): where two vehicles may meet.

On a road-plane lattice (cells of ``cell_m``, cell ``(ix, iy)`` spans ``[ix·c, (ix+1)·c)``), each
vehicle's occupancy probability at a horizon is its footprint, shifted to the predicted centre,
convolved with the Gaussian of that centre (rasterise the polygon, multiply its FFT by the
Gaussian's analytic transfer function, which handles any covariance, correlated or not).  The
danger of a cell is the probability that two or more vehicles occupy it:

    D = 1 - Π(1-p_i) - Σ_i p_i Π_{j≠i}(1-p_j)

evaluated in product form, the vehicles added one by one to P(none), P(exactly one) and
P(two or more): sums of non-negative products, exact where footprints are sharp (p = 1) and
without the cancellation of the difference form where the danger is tiny. Only vehicles whose
windows overlap another's can make danger, so only they are rasterised: the cost follows the close
pairs, not the traffic. For the same reason a two-vehicle group's danger is evaluated only where its
two windows intersect, and a footprint's raster only around its bounding box; both give exactly the
numbers the whole windows would. Windows are blurred in one batch padded to the largest, unless the
padding costs more than the extra calls of batching them by size class (a young track's wide
covariance beside sharp ones): then by size class.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
from scipy import ndimage

from service.collision import collision_probability
from service.danger_config import DangerConfig
from service.gaps import quads_touch
from service.safety import VehicleBatch, inside_convex

_ONE = 1.0 - 1e-12  # occupancy this close to 1 is certain


@dataclass
class CrashPrediction:
    """Two vehicles whose predicted occupancies overlap with danger at or above the threshold."""

    pair: tuple[int, int]  # vehicle ids, ascending
    horizon_s: float  # earliest horizon at which the threshold is reached
    danger: float  # highest danger over the horizons
    location: tuple[float, float]  # road point (m): the predicted contact, else the danger peak at ``horizon_s``
    contact_s: float | None = None  # when the predicted (mean) footprints first touch, if they do by ``horizon_s``


@dataclass
class DangerGrid:
    """A patch of the road lattice: ``danger[iy, ix]`` is the cell with lower-left corner ``origin + (ix, iy)·cell``."""

    origin: tuple[float, float]
    cell: float
    danger: np.ndarray  # (rows = y, cols = x)

    def to_json(self) -> dict:
        return {
            "origin_m": list(self.origin),
            "cell_m": self.cell,
            "shape": list(self.danger.shape),
            "danger": np.round(self.danger, 4).tolist(),
        }


@dataclass
class DangerMapResult:
    horizons: np.ndarray  # (K,) seconds evaluated
    peak: np.ndarray  # (K,) highest danger at each horizon
    peak_xy: np.ndarray  # (K, 2) where it is (nan when the map is empty)
    predictions: list[CrashPrediction] = field(default_factory=list)
    grid: DangerGrid | None = None  # max over horizons, when asked for

    @property
    def max_danger(self) -> float:
        return float(self.peak.max()) if self.peak.size else 0.0


def combine_danger(p: np.ndarray, axis: int = 0) -> np.ndarray:
    """P(two or more occupied) from independent occupancy probabilities ``p`` along ``axis``."""
    p = np.moveaxis(np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0), axis, 0)
    none, one, two = np.ones(p.shape[1:]), np.zeros(p.shape[1:]), np.zeros(p.shape[1:])
    for pk in p:
        none, one, two = _add_occupant(none, one, two, pk)
    return np.minimum(two, 1.0)


def _add_occupant(
    none: np.ndarray, one: np.ndarray, two: np.ndarray, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # P(no occupant), P(exactly one), P(two or more) after one more independent occupant of probability
    # p: a sum of non-negative products, so no cancellation where the danger is tiny beside p (the
    # difference form 1 - P0 - P1 loses it there) and exact where occupancy is certain (p = 1).
    return none * (1.0 - p), one * (1.0 - p) + none * p, two + one * p


def _window_bounds(fp: np.ndarray, cov: np.ndarray, cfg: DangerConfig) -> tuple[np.ndarray, np.ndarray]:
    sig = np.sqrt(np.maximum(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1), 0.0))
    return fp.min(axis=1) - cfg.blur_sigmas * sig, fp.max(axis=1) + cfg.blur_sigmas * sig


def occupancy_windows(
    footprints: np.ndarray, cov: np.ndarray, cfg: DangerConfig | None = None, size: tuple[int, int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy probability of each (already shifted) footprint blurred by its centre's Gaussian.

    footprints (M, 4, 2) m, cov (M, 2, 2) m².  Returns ``p`` (M, rows, cols) on windows of the
    lattice and ``i0`` (M, 2), the lattice index (ix, iy) of each window's cell [0, 0].  The window
    covers the footprint plus ``blur_sigmas`` standard deviations (at most ``max_window_m``).
    """
    cfg = cfg or DangerConfig()
    fp = np.asarray(footprints, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    m = len(fp)
    if fp.shape != (m, 4, 2) or cov.shape != (m, 2, 2):
        raise ValueError(
            f"occupancy_windows: expected footprints (M, 4, 2) and cov (M, 2, 2), got {fp.shape}, {cov.shape}"
        )
    if not np.isfinite(cov).all():
        raise ValueError("occupancy_windows: covariances must be finite")
    if m:
        # A filter's covariance can come out slightly asymmetric or indefinite from round-off; a negative
        # variance would make the Gaussian's transfer function grow without bound, so the indefinite
        # ones (a 2x2 test: both variances and the determinant non-negative) are projected onto PSD.
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        bad = (a < 0.0) | (d < 0.0) | (a * d < b * b)
        if bad.any():
            ev, vec = np.linalg.eigh(cov[bad])
            cov[bad] = np.einsum("mij,mj,mkj->mik", vec, np.maximum(ev, 0.0), vec)
    c = cfg.cell_m
    cap = int(np.ceil(cfg.max_window_m / c))
    lo, hi = _window_bounds(fp, cov, cfg)
    ilo = np.floor(lo / c).astype(np.int64)
    ihi = np.floor(hi / c).astype(np.int64)
    if size is None:
        need = np.minimum((ihi - ilo).max(axis=0) + 1, cap) if m else np.array([1, 1])
        size = (scipy.fft.next_fast_len(int(need[1]), real=True), scipy.fft.next_fast_len(int(need[0]), real=True))
    rows, cols = size
    # Centre each vehicle's extent in the common window (a window capped below its need is centred too).
    slack = np.array([cols, rows]) - (ihi - ilo + 1)
    i0 = ilo - slack // 2
    if m == 0:
        return np.zeros((0, rows, cols)), i0
    ky, kx = _frequencies(rows, cols, c)
    sxx, sxy, syy = (
        cov[:, 0, 0][:, None, None],
        0.5 * (cov[:, 0, 1] + cov[:, 1, 0])[:, None, None],
        cov[:, 1, 1][:, None, None],
    )
    # The Gaussian's transfer function.  Uncorrelated, it factors into two exponentials on the axes'
    # frequencies (cheaper); correlated, it must be one exponential of the whole (non-positive) quadratic
    # form: factored, the cross term alone can overflow where the axis terms underflow (0 x inf = NaN).
    spec = _raster_spectra(fp, i0, rows, cols, c)
    if (sxy != 0.0).any():
        spec *= np.exp(-2.0 * np.pi**2 * (syy * ky**2 + sxx * kx**2 + 2.0 * sxy * (ky * kx)))
    else:
        spec *= np.exp(-2.0 * np.pi**2 * syy * ky**2) * np.exp(-2.0 * np.pi**2 * sxx * kx**2)
    # spec is this function's own temporary: the inverse may work in place (no internal copy).
    p = scipy.fft.irfft2(spec, s=(rows, cols), axes=(1, 2), overwrite_x=True)
    # FFT round-off (~1e-16) is no occupancy: snap it so that sharp footprints stay exactly 0 / 1.
    p[p < 1e-12] = 0.0
    p[p > _ONE] = 1.0
    return p, i0


@functools.lru_cache(maxsize=64)
def _frequencies(rows: int, cols: int, c: float) -> tuple[np.ndarray, np.ndarray]:
    """The window's frequencies (ky (1, rows, 1), kx (1, 1, cols // 2 + 1)), read-only: a few sizes recur."""
    ky = np.fft.fftfreq(rows, d=c)[None, :, None]
    kx = np.fft.rfftfreq(cols, d=c)[None, None, :]
    ky.flags.writeable = kx.flags.writeable = False
    return ky, kx


def _strictly_convex(fp: np.ndarray) -> np.ndarray:
    """Whether each quadrangle (M, 4, 2) turns the same way, not straight, at all four corners."""
    nxt = [1, 2, 3, 0]
    e = fp[:, nxt] - fp
    en = e[:, nxt]
    turn = e[:, :, 0] * en[:, :, 1] - e[:, :, 1] * en[:, :, 0]
    return (turn.min(axis=1) > 0) | (turn.max(axis=1) < 0)


def _raster_band(
    fp: np.ndarray, i0: np.ndarray, rows: int, cols: int, c: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Footprints (M, 4, 2) rasterised (cell centres inside) around their bounding boxes in windows (rows, cols).

    Returns (sub, ox, oy): ``sub`` (M, bh, bw) the cells of each window from column ``ox``, row
    ``oy`` on; every cell outside is empty.  A footprint covers a few cells of its window, so only
    its bounding box (padded by two cells) is tested: a cell centre beyond it lies outside a
    strictly convex quadrangle by far more than any round-off, so the cells are exactly those the
    whole-window test finds.  None for degenerate or non-convex quadrangles, where that fails.
    """
    m = len(fp)
    if m == 0 or not _strictly_convex(fp).all():
        return None
    pad = 2
    blo = np.floor(fp.min(axis=1) / c).astype(np.int64) - i0 - pad  # window-local cell (ix, iy)
    bhi = np.floor(fp.max(axis=1) / c).astype(np.int64) - i0 + pad + 1
    bw, bh = (bhi - blo).max(axis=0)
    if bw >= cols or bh >= rows:
        return None
    ox = np.minimum(np.maximum(blo[:, 0], 0), cols - bw)  # np.clip, without its overhead
    oy = np.minimum(np.maximum(blo[:, 1], 0), rows - bh)
    # Same cell-centre arithmetic as the whole-window test, (integer index + 0.5) * c.
    cx = ((i0[:, 0:1] + ox[:, None] + np.arange(bw)[None, :] + 0.5) * c)[:, None, :]  # (M, 1, bw)
    cy = ((i0[:, 1:2] + oy[:, None] + np.arange(bh)[None, :] + 0.5) * c)[:, :, None]  # (M, bh, 1)
    return inside_convex(fp, cx, cy), ox, oy


def _raster_windows(fp: np.ndarray, i0: np.ndarray, rows: int, cols: int, c: float) -> np.ndarray:
    """Footprints (M, 4, 2) rasterised (cell centres inside) on their windows (M, rows, cols) at lattice ``i0``."""
    band = _raster_band(fp, i0, rows, cols, c)
    if band is None:
        cx = ((i0[:, 0:1] + np.arange(cols)[None, :] + 0.5) * c)[:, None, :]  # (M, 1, cols)
        cy = ((i0[:, 1:2] + np.arange(rows)[None, :] + 0.5) * c)[:, :, None]  # (M, rows, 1)
        return inside_convex(fp, cx, cy).astype(np.float64)
    sub, ox, oy = band
    bh, bw = sub.shape[1:]
    raster = np.zeros((len(fp), rows, cols))
    for k, (x0, y0) in enumerate(zip(ox.tolist(), oy.tolist(), strict=True)):
        raster[k, y0 : y0 + bh, x0 : x0 + bw] = sub[k]
    return raster


def _raster_spectra(fp: np.ndarray, i0: np.ndarray, rows: int, cols: int, c: float) -> np.ndarray:
    """``rfft2`` (M, rows, cols // 2 + 1) of the footprints' window rasters.

    rfft2 is a real transform along the rows followed by a complex one along the columns; the
    rows outside a footprint's band are empty and so are their transforms, so only the band's rows
    are transformed (the same numbers: each row's transform does not depend on the others).
    """
    band = _raster_band(fp, i0, rows, cols, c)
    if band is None:
        return scipy.fft.rfft2(_raster_windows(fp, i0, rows, cols, c), axes=(1, 2))
    sub, ox, oy = band
    m, bh, bw = sub.shape
    rows_in = np.zeros((m, bh, cols))
    for k, x0 in enumerate(ox.tolist()):
        rows_in[k, :, x0 : x0 + bw] = sub[k]
    part = scipy.fft.rfft(rows_in, axis=2)
    spec = np.zeros((m, rows, cols // 2 + 1), dtype=part.dtype)
    for k, y0 in enumerate(oy.tolist()):
        spec[k, y0 : y0 + bh] = part[k]
    return scipy.fft.fft(spec, axis=1, overwrite_x=True)


@dataclass
class _Windows:
    """Occupancy windows of several sizes, stored flat: cell (row r, col c) of window k is
    ``values[base[k] + r * cols[k] + c]``, the window's cell [0, 0] being lattice cell ``i0[k]`` (ix, iy).
    """

    values: np.ndarray  # flat
    base: np.ndarray  # (M,) int
    rows: np.ndarray  # (M,) int
    cols: np.ndarray  # (M,) int
    i0: np.ndarray  # (M, 2) int
    p3: np.ndarray | None = None  # (M, rows, cols) view of ``values`` when all windows have one size

    def window(self, k: int) -> np.ndarray:
        """Window k as a (rows, cols) view."""
        if self.p3 is not None:
            return self.p3[k]
        r, c = int(self.rows[k]), int(self.cols[k])
        return self.values[self.base[k] : self.base[k] + r * c].reshape(r, c)

    def at(self, k: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Occupancy of window k at its cell (r, c), all broadcast (the cells must lie in the windows)."""
        return self.values[self.base[k] + r * self.cols[k] + c]


# One more `occupancy_windows` call costs about what blurring this many more cells does (its fixed
# numpy and FFT set-up against the FFTs' cost per cell; both scale alike with the machine's speed).
_CALL_CELLS = 1 << 14


def _occupancy(fp: np.ndarray, cov: np.ndarray, cfg: DangerConfig) -> _Windows:
    """`occupancy_windows` of every candidate, in batches of similar window size.

    One batch pads every window to the largest; one young track's wide covariance then makes all
    windows of the frame large.  So windows are batched by the power-of-two class of their own size
    whenever the cells that saves outweigh the extra calls (`_CALL_CELLS` each).  A window's values
    depend on its size only through the Gaussian's periodic wrap and its Nyquist term, as they
    already did through the frame's largest window: on the synthetic suite the frame's highest danger
    moved by 1e-4 or more in 59 of 6000 frames, at most by 0.003 (wide, capped windows after a
    crash), and no alert came or went (a few severities moved in the fifth digit).
    """
    m = len(fp)
    c = cfg.cell_m
    cap = int(np.ceil(cfg.max_window_m / c))
    key = inv = None
    if m > 1:
        lo, hi = _window_bounds(fp, cov, cfg)
        need = np.minimum(np.floor(hi / c).astype(np.int64) - np.floor(lo / c).astype(np.int64) + 1, cap)
        cls = np.ceil(np.log2(np.maximum(need, 1))).astype(np.int64)
        key, inv = np.unique(cls[:, 0] * 64 + cls[:, 1], return_inverse=True)
        if len(key) > 1:
            big = np.zeros((len(key), 2), dtype=np.int64)
            np.maximum.at(big, inv, need)
            per_class = int((np.bincount(inv) * big[:, 0] * big[:, 1]).sum())
            padded = m * int(need[:, 0].max()) * int(need[:, 1].max())
            if padded - per_class <= (len(key) - 1) * _CALL_CELLS:
                key = None
    if key is None or len(key) == 1:
        p, i0 = occupancy_windows(fp, cov, cfg)
        _, rows, cols = p.shape
        return _Windows(
            p.reshape(-1), np.arange(m) * (rows * cols), np.full(m, rows), np.full(m, cols), i0.astype(np.int64), p
        )
    parts, base = [], np.zeros(m, dtype=np.int64)
    rows_k, cols_k = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
    i0_k = np.zeros((m, 2), dtype=np.int64)
    start = 0
    for kk in range(len(key)):
        sel = np.nonzero(inv == kk)[0]
        p, i0 = occupancy_windows(fp[sel], cov[sel], cfg)
        _, rows, cols = p.shape
        base[sel] = start + np.arange(len(sel)) * (rows * cols)
        rows_k[sel], cols_k[sel], i0_k[sel] = rows, cols, i0
        parts.append(p.reshape(-1))
        start += p.size
    return _Windows(np.concatenate(parts), base, rows_k, cols_k, i0_k)


def _close_pairs(lo: np.ndarray, hi: np.ndarray, var: np.ndarray, sigmas: float) -> np.ndarray:
    """Which pairs of footprint boxes [lo, hi] (K horizons, N, 2), their centres uncertain by per-axis
    variances ``var`` (K, N, 2), may overlap: (K, N, N) bool, upper triangle (i < j) only.

    Two vehicles can both occupy a cell only if their footprints overlap, and they overlap only if
    their relative shift bridges the gap between their boxes on both axes; on an axis it is a
    Gaussian of variance var_i + var_j.  A pair farther apart than ``sigmas`` of that on either axis
    makes no danger above the one-sided tail there (2.3 % at 2 sigmas) anywhere.  (Each vehicle's
    box grown by ``sigmas`` of its own, the test this replaced, kept pairs up to sigma_i + sigma_j
    apart: as sure, but up to 1.4 times as far, and so twice as many pairs of followers at 1.5 s.)
    """
    close = None
    s2 = sigmas * sigmas
    for ax in (0, 1):  # (axis by axis: 4x cheaper than the (K, N, N, 2) arrays and np.all over the last)
        lo_a, hi_a, var_a = lo[..., ax], hi[..., ax], var[..., ax]
        gap = np.maximum(lo_a[:, None, :] - hi_a[:, :, None], lo_a[:, :, None] - hi_a[:, None, :])  # (K, N, N)
        np.maximum(gap, 0.0, out=gap)  # (boxes that overlap on this axis: no gap)
        near = gap * gap <= s2 * (var_a[:, :, None] + var_a[:, None, :])
        close = near if close is None else close & near
    return np.triu(close, k=1)


def _groups(close: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vehicles in a close pair (`_close_pairs`, (K horizons, N, N) upper triangle) at one horizon, grouped
    transitively.  Returns (horizon index, vehicle index, group label) of every member.
    """
    k, n = close.shape[:2]
    kk, a, b = np.nonzero(close)
    if len(kk) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    u, v = kk * n + a, kk * n + b
    nodes = np.unique(np.concatenate([u, v]))
    if len(nodes) == 2 * len(u):
        # Disjoint pairs (the usual frame): the union-find below would make each pair's second node
        # the root of its first; the same labels without the loop.
        roots = nodes.copy()
        roots[np.searchsorted(nodes, u)] = v
        _, labels = np.unique(roots, return_inverse=True)
        return nodes // n, nodes % n, labels.reshape(-1).astype(np.int64)
    # Union-find over the (few) overlapping pairs.
    parent = dict.fromkeys(nodes.tolist())
    for x in parent:
        parent[x] = x

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for x, y in zip(u.tolist(), v.tolist(), strict=True):
        rx, ry = find(x), find(y)
        if rx != ry:
            parent[rx] = ry
    roots = np.array([find(x) for x in nodes.tolist()])
    _, labels = np.unique(roots, return_inverse=True)
    return nodes // n, nodes % n, labels.astype(np.int64)


def _atlas(
    win: _Windows, group: np.ndarray, n_groups: int, overlap_only: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Danger canvases of all groups at once, packed one after another in a flat "atlas".

    ``win`` holds M windows, each in one of ``n_groups`` groups.  Returns the flat danger atlas, each
    group's canvas (lattice lo ix, iy, width, height) and its start in the atlas.  A group's canvas
    covers all of its windows; its members are added to it one at a time (`_add_general`).  Most
    groups are two vehicles, though, and danger needs two occupants: with ``overlap_only`` such a
    group's canvas is the intersection of its two windows (elsewhere the danger is 0), and its danger
    is the product there, to the bit what adding the two members gives.
    """
    m = len(win.i0)
    i0 = win.i0
    size_w = np.stack([win.cols, win.rows], axis=1)  # (M, 2) window sides (x, y) in cells
    lo = np.full((n_groups, 2), np.iinfo(np.int64).max)
    hi = np.full((n_groups, 2), np.iinfo(np.int64).min)
    np.minimum.at(lo, group, i0)
    np.maximum.at(hi, group, i0 + size_w)
    pair_a = pair_b = pair_g = np.zeros(0, dtype=np.int64)
    if overlap_only:
        two = np.nonzero(np.bincount(group, minlength=n_groups)[group] == 2)[0]  # windows, ascending
        o = np.argsort(group[two], kind="stable")
        ab = two[o].reshape(-1, 2)  # (a, b), a < b: the order the general case would add them in
        plo = np.maximum(i0[ab[:, 0]], i0[ab[:, 1]])
        phi = np.minimum(i0[ab[:, 0]] + size_w[ab[:, 0]], i0[ab[:, 1]] + size_w[ab[:, 1]])
        meet = np.all(phi > plo, axis=1)  # windows that do not meet: left to the general case
        pair_a, pair_b, pair_g = ab[meet, 0], ab[meet, 1], group[ab[meet, 0]]
        lo[pair_g], hi[pair_g] = plo[meet], phi[meet]
    wh = hi - lo
    size = wh[:, 0] * wh[:, 1]
    start = np.concatenate([[0], np.cumsum(size)[:-1]])
    total = int(size.sum())
    general = np.ones(m, dtype=bool)
    general[pair_a] = general[pair_b] = False
    if not np.any(general):
        danger = np.zeros(total)
    else:
        p_two = _add_general(win, group, np.nonzero(general)[0], lo, wh, start, total)
        danger = np.minimum(p_two, 1.0, out=p_two)
    if len(pair_g):
        # Only the cells of each pair's canvas, row-major: a rectangle of each of its two windows, and
        # P(both) there (what `_add_occupant` gives for two, to the bit), written into the atlas.
        ya, xa = (lo[pair_g, 1] - i0[pair_a, 1]).tolist(), (lo[pair_g, 0] - i0[pair_a, 0]).tolist()
        yb, xb = (lo[pair_g, 1] - i0[pair_b, 1]).tolist(), (lo[pair_g, 0] - i0[pair_b, 0]).tolist()
        hs, ws, s0 = wh[pair_g, 1].tolist(), wh[pair_g, 0].tolist(), start[pair_g].tolist()
        for q, (a, b) in enumerate(zip(pair_a.tolist(), pair_b.tolist(), strict=True)):
            h, w = hs[q], ws[q]
            np.multiply(
                win.window(a)[ya[q] : ya[q] + h, xa[q] : xa[q] + w],
                win.window(b)[yb[q] : yb[q] + h, xb[q] : xb[q] + w],
                out=danger[s0[q] : s0[q] + h * w].reshape(h, w),
            )
    canvas = np.concatenate([lo, wh], axis=1)
    return danger, canvas, start


def _add_general(
    win: _Windows, group: np.ndarray, gk: np.ndarray, lo: np.ndarray, wh: np.ndarray, start: np.ndarray, total: int
) -> np.ndarray:
    """P(two or more) on the atlas (flat, ``total`` cells) from the windows ``gk`` of the general groups.

    Each window is added (`_add_occupant`) on its rectangle of its group's canvas, the members of a
    group in window order; the groups' canvases are disjoint.  Whole windows are added, empty cells
    too: they change no probability (x * 1 and x + 0 are exact).  (Gathering every group's i-th
    member into one fancy-indexed pass, as this once did, cost more even for 90 windows in three groups.)
    """
    p_none, p_one, p_two = np.ones(total), np.zeros(total), np.zeros(total)
    order = gk[np.argsort(group[gk], kind="stable")]
    g_of = group[order].tolist()
    first = [True] + [a != b for a, b in zip(g_of[:-1], g_of[1:], strict=True)]
    for k, g, new_group in zip(order.tolist(), g_of, first, strict=True):
        w, h = int(wh[g, 0]), int(wh[g, 1])
        s0 = int(start[g])
        y0, x0 = int(win.i0[k, 1] - lo[g, 1]), int(win.i0[k, 0] - lo[g, 0])
        rows, cols = int(win.rows[k]), int(win.cols[k])
        pr = win.window(k)
        cells = (slice(y0, y0 + rows), slice(x0, x0 + cols))
        none = p_none[s0 : s0 + w * h].reshape(h, w)[cells]
        one = p_one[s0 : s0 + w * h].reshape(h, w)[cells]
        two = p_two[s0 : s0 + w * h].reshape(h, w)[cells]
        if new_group:  # `_add_occupant` on (1, 0, 0), to the bit
            none[...], one[...] = 1.0 - pr, pr
        else:
            none[...], one[...], two[...] = _add_occupant(none, one, two, pr)
    return p_two


def danger_map(batch: VehicleBatch, cfg: DangerConfig | None = None, keep_grid: bool = False) -> DangerMapResult:
    """The danger map at every prediction horizon up to ``map_max_horizon_s``, and the crashes it predicts."""
    cfg = cfg or DangerConfig()
    hz_idx = np.nonzero(batch.horizons <= cfg.map_max_horizon_s + 1e-9)[0]
    hz = batch.horizons[hz_idx]
    k = len(hz)
    peak = np.zeros(k)
    peak_xy = np.full((k, 2), np.nan)
    # A track younger than `predict_min_obs` fixes has a velocity that is mostly its prior: its 2 s
    # covariance spans half the road, it would cost more than all the others together, and nothing
    # may be predicted from it (the events ignore such pairs).  The map is of vehicles it can trust.
    young = batch.n_obs < cfg.predict_min_obs
    if young.any():
        batch = batch.take(~young)
    c = cfg.cell_m
    n = len(batch)
    if n < 2 or k == 0:
        return DangerMapResult(hz, peak, peak_xy)
    # Candidates of every horizon, grouped by closeness; all rasterised and blurred in one batch.
    # Danger needs two vehicles likely on one cell: only pairs whose footprints overlap with more than
    # a few per cent probability (candidate_sigmas, `_close_pairs`) are mapped.
    shift = batch.pred_mean[:, hz_idx] - batch.pos[:, None, :]  # (N, K, 2)
    cov_k = batch.pred_cov[:, hz_idx]  # (N, K, 2, 2)
    var = np.maximum(np.stack([cov_k[..., 0, 0], cov_k[..., 1, 1]], axis=-1), 0.0).transpose(1, 0, 2)  # (K, N, 2)
    lo = (batch.footprint.min(axis=1)[:, None, :] + shift).transpose(1, 0, 2)  # (K, N, 2)
    hi = (batch.footprint.max(axis=1)[:, None, :] + shift).transpose(1, 0, 2)
    close = _close_pairs(lo, hi, var, cfg.candidate_sigmas)
    cand_k, owner_all, group_all = _groups(close)
    if len(owner_all) == 0:
        return DangerMapResult(hz, peak, peak_xy)
    n_groups = int(group_all.max()) + 1
    group_hz = np.zeros(n_groups, dtype=np.int64)
    group_hz[group_all] = cand_k
    fp_all = batch.footprint[owner_all] + shift[owner_all, cand_k][:, None, :]
    cov_all = cov_k[owner_all, cand_k]
    win = _occupancy(fp_all, cov_all, cfg)
    danger, canvas, start = _atlas(win, group_all, n_groups, overlap_only=not keep_grid)
    # Peak of each group (segments of the atlas), then of each horizon.
    gmax = np.maximum.reduceat(danger, start)
    for g in np.argsort(-gmax):
        kk = group_hz[g]
        if gmax[g] > peak[kk]:
            peak[kk] = gmax[g]
            w = canvas[g, 2]
            r, col = divmod(int(np.argmax(danger[start[g] : start[g] + w * canvas[g, 3]])), int(w))
            peak_xy[kk] = (canvas[g, :2] + np.array([col, r]) + 0.5) * c
    by_cell = cfg.crash_measure == "cell"
    preds = {} if by_cell else _collision_predictions(batch, close, hz_idx, cfg)
    for g in np.nonzero(gmax >= cfg.crash_danger)[0] if by_cell else ():
        lo_idx, (w, h) = canvas[g, :2], canvas[g, 2:]
        dmap = danger[start[g] : start[g] + w * h].reshape(h, w)
        sel = np.nonzero(group_all == g)[0]
        if len(sel) == 2:  # the usual case: the pair is known, its peak is the group's
            peaks = [divmod(int(np.argmax(dmap)), int(w))]
        else:  # several vehicles: every hot region gets its own pair
            labels, nlab = ndimage.label(dmap >= cfg.crash_danger)
            peaks = ndimage.maximum_position(dmap, labels, index=np.arange(1, nlab + 1))
        for rr, cc in peaks:
            # Who is there: each member's occupancy at the peak cell (0 outside its window).
            lr = lo_idx[1] + rr - win.i0[sel, 1]
            lc = lo_idx[0] + cc - win.i0[sel, 0]
            inside = (lr >= 0) & (lr < win.rows[sel]) & (lc >= 0) & (lc < win.cols[sel])
            occ = np.zeros(len(sel))
            occ[inside] = win.at(sel[inside], lr[inside], lc[inside])
            top = np.argsort(occ)[::-1][:2]
            pair = tuple(sorted(int(batch.ids[owner_all[sel[t]]]) for t in top))
            val = float(dmap[rr, cc])
            loc = (float((lo_idx[0] + cc + 0.5) * c), float((lo_idx[1] + rr + 0.5) * c))
            cur = preds.get(pair)
            horizon = float(hz[group_hz[g]])
            if cur is None:
                preds[pair] = CrashPrediction(pair, horizon, val, loc)
            else:
                if horizon < cur.horizon_s:
                    cur.horizon_s, cur.location = horizon, loc
                cur.danger = max(cur.danger, val)
    grid = None
    if keep_grid:
        layers = []
        for g in range(n_groups):
            w, h = canvas[g, 2:]
            layers.append((danger[start[g] : start[g] + w * h].reshape(h, w), canvas[g, :2]))
        grid = _merge_layers(layers, c)
    out = sorted(preds.values(), key=lambda pr: pr.pair)
    _refine_contacts(batch, out)
    return DangerMapResult(hz, peak, peak_xy, out, grid)


def _collision_predictions(
    batch: VehicleBatch, close: np.ndarray, hz_idx: np.ndarray, cfg: DangerConfig
) -> dict[tuple[int, int], CrashPrediction]:
    """Crash predictions from the pairs' overlap probabilities (`service.collision`) at every horizon.

    ``close`` (K horizons, N, N) holds the candidate pairs (`_close_pairs`): any other pair overlaps with
    under a few per cent probability.  A pair is predicted to crash at the earliest horizon whose overlap
    probability reaches ``crash_danger``; its danger is the highest over the horizons, its location
    the midpoint of the two predicted centres there (`_refine_contacts` moves it to the contact).
    """
    kk, a, b = np.nonzero(close)
    if len(kk) == 0:
        return {}
    h = hz_idx[kk]
    shape = batch.footprint - batch.pos[:, None, :]
    prob = collision_probability(
        shape[a], shape[b], batch.pred_mean[a, h], batch.pred_mean[b, h], batch.pred_cov[a, h], batch.pred_cov[b, h]
    )
    preds: dict[tuple[int, int], CrashPrediction] = {}
    ids = batch.ids
    for q in np.nonzero(prob >= cfg.crash_danger)[0].tolist():  # (kk ascending: earliest horizon first)
        ia, ib = int(a[q]), int(b[q])
        pair = (int(ids[ia]), int(ids[ib])) if ids[ia] < ids[ib] else (int(ids[ib]), int(ids[ia]))
        cur = preds.get(pair)
        if cur is None:
            mid = 0.5 * (batch.pred_mean[ia, h[q]] + batch.pred_mean[ib, h[q]])
            preds[pair] = CrashPrediction(
                pair, float(batch.horizons[h[q]]), float(prob[q]), (float(mid[0]), float(mid[1]))
            )
        else:
            cur.danger = max(cur.danger, float(prob[q]))
    return preds


def _refine_contacts(batch: VehicleBatch, preds: list[CrashPrediction], steps: int = 32) -> None:
    """Time and place of the first contact of the predicted mean footprints, between the horizons.

    The horizons are coarse (a crash found at 1.5 s may begin at 0.9 s, 20 m before the overlap
    seen at 1.5 s), so the mean trajectories are interpolated finely up to the horizon and the
    first touching step gives ``contact_s`` and the location (midway between the two centres).
    All predictions at once: one touching test (`quads_touch`) over (predictions x steps) footprint pairs.
    """
    if not preds:
        return
    index = {int(v): k for k, v in enumerate(batch.ids.tolist())}
    ij = np.array([(index[pr.pair[0]], index[pr.pair[1]]) for pr in preds])  # (P, 2)
    hz = np.concatenate([[0.0], batch.horizons])  # (H+1,)
    tau = np.linspace(0.0, 1.0, steps + 1)[None, :] * np.array([pr.horizon_s for pr in preds])[:, None]  # (P, S)
    seg = np.clip(np.searchsorted(hz, tau, side="right") - 1, 0, len(hz) - 2)
    frac = ((tau - hz[seg]) / (hz[seg + 1] - hz[seg]))[..., None]
    shifts = []
    for col in (0, 1):
        k = ij[:, col]
        path = np.concatenate([batch.pos[k][:, None, :], batch.pred_mean[k]], axis=1)  # (P, H+1, 2)
        a = np.take_along_axis(path, seg[..., None], axis=1)
        b = np.take_along_axis(path, seg[..., None] + 1, axis=1)
        shifts.append(a + frac * (b - a) - batch.pos[k][:, None, :])  # (P, S, 2)
    fa = batch.footprint[ij[:, 0]][:, None] + shifts[0][:, :, None, :]  # (P, S, 4, 2)
    fb = batch.footprint[ij[:, 1]][:, None] + shifts[1][:, :, None, :]
    touch = quads_touch(fa.reshape(-1, 4, 2), fb.reshape(-1, 4, 2)).reshape(fa.shape[:2])  # (P, S)
    for p, pr in enumerate(preds):
        hit = np.nonzero(touch[p])[0]
        if len(hit):
            k = int(hit[0])
            ca = batch.pos[ij[p, 0]] + shifts[0][p, k]
            cb = batch.pos[ij[p, 1]] + shifts[1][p, k]
            pr.contact_s = float(tau[p, k])
            mid = 0.5 * (ca + cb)
            pr.location = (float(mid[0]), float(mid[1]))


def _merge_layers(layers: list[tuple[np.ndarray, np.ndarray]], cell: float) -> DangerGrid:
    """One grid covering every canvas, each cell the highest danger over the horizons."""
    lo = np.min([lo for _, lo in layers], axis=0)
    hi = np.max([lo + np.array(d.shape[::-1]) for d, lo in layers], axis=0)
    out = np.zeros((int(hi[1] - lo[1]), int(hi[0] - lo[0])))
    for d, l0 in layers:
        oy, ox = l0[1] - lo[1], l0[0] - lo[0]
        sub = out[oy : oy + d.shape[0], ox : ox + d.shape[1]]
        np.maximum(sub, d, out=sub)
    return DangerGrid((float(lo[0] * cell), float(lo[1] * cell)), cell, out)
