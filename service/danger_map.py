"""The danger map (DESIGN.md step 6, the paper's "danger recognition"): where two vehicles may meet.

On a road-plane lattice (cells of ``cell_m``, cell ``(ix, iy)`` spans ``[ix·c, (ix+1)·c)``), each
vehicle's occupancy probability at a horizon is its footprint, shifted to the predicted centre,
convolved with the Gaussian of that centre (rasterise the polygon, multiply its FFT by the
Gaussian's analytic transfer function, which handles any covariance, correlated or not).  The
danger of a cell is the probability that two or more vehicles occupy it:

    D = 1 - Π(1-p_i) - Σ_i p_i Π_{j≠i}(1-p_j)

evaluated in the log domain with certain occupancy (p = 1) counted apart, so it stays exact where
footprints are sharp.  Only vehicles whose windows overlap another's can make danger, so only
they are rasterised: the cost follows the close pairs, not the traffic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.fft
from scipy import ndimage

from service.danger_config import DangerConfig
from service.gaps import quad_distance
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
    p = np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)
    ones = p >= _ONE
    c1 = ones.sum(axis=axis)
    q = np.where(ones, 0.0, p)
    log0 = np.log1p(-q).sum(axis=axis)
    ratio = (q / (1.0 - q)).sum(axis=axis)
    return _danger_from_sums(c1, log0, ratio)


def _danger_from_sums(c1: np.ndarray, log0: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    # c1 certain occupants; log0 = Σ log(1-p) and ratio = Σ p/(1-p) over the uncertain ones:
    # P0 = e^log0, P1 = e^log0·ratio, so D = 1 - e^log0·(1 + ratio) = -expm1(log0) - e^log0·ratio.
    e = np.exp(log0)
    d_none = -np.expm1(log0) - e * ratio
    d_one = -np.expm1(log0)
    d = np.where(c1 >= 2, 1.0, np.where(c1 == 1, d_one, d_none))
    return np.clip(d, 0.0, 1.0)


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
    if not np.all(np.isfinite(cov)):
        raise ValueError("occupancy_windows: covariances must be finite")
    if m:
        # A filter's covariance can come out slightly asymmetric or indefinite from round-off; a negative
        # variance would make the Gaussian's transfer function grow without bound, so project onto PSD.
        ev, vec = np.linalg.eigh(0.5 * (cov + cov.transpose(0, 2, 1)))
        cov = np.einsum("mij,mj,mkj->mik", vec, np.maximum(ev, 0.0), vec)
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
    cx = ((i0[:, 0:1] + np.arange(cols)[None, :] + 0.5) * c)[:, None, :]  # (M, 1, cols)
    cy = ((i0[:, 1:2] + np.arange(rows)[None, :] + 0.5) * c)[:, :, None]  # (M, rows, 1)
    raster = inside_convex(fp, cx, cy).astype(np.float64)  # (M, rows, cols)
    ky = np.fft.fftfreq(rows, d=c)[None, :, None]
    kx = np.fft.rfftfreq(cols, d=c)[None, None, :]
    sxx, sxy, syy = (
        cov[:, 0, 0][:, None, None],
        0.5 * (cov[:, 0, 1] + cov[:, 1, 0])[:, None, None],
        cov[:, 1, 1][:, None, None],
    )
    gauss = np.exp(-2.0 * np.pi**2 * (sxx * kx**2 + 2.0 * sxy * kx * ky + syy * ky**2))
    p = scipy.fft.irfft2(scipy.fft.rfft2(raster, axes=(1, 2)) * gauss, s=(rows, cols), axes=(1, 2))
    # FFT round-off (~1e-16) is no occupancy: snap it so that sharp footprints stay exactly 0 / 1.
    p[p < 1e-12] = 0.0
    p[p > _ONE] = 1.0
    return p, i0


def _groups(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vehicles whose boxes [lo, hi] (K horizons, N, 2) overlap another's at the same horizon, grouped
    transitively.  Returns (horizon index, vehicle index, group label) of every member.
    """
    k, n = lo.shape[:2]
    lx, ly, hx, hy = lo[..., 0], lo[..., 1], hi[..., 0], hi[..., 1]
    ov = (lx[:, :, None] <= hx[:, None, :]) & (lx[:, None, :] <= hx[:, :, None])
    ov &= ly[:, :, None] <= hy[:, None, :]
    ov &= ly[:, None, :] <= hy[:, :, None]
    kk, a, b = np.nonzero(np.triu(ov, k=1))
    if len(kk) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    u, v = kk * n + a, kk * n + b
    nodes = np.unique(np.concatenate([u, v]))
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
    p: np.ndarray, i0: np.ndarray, group: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Danger canvases of all groups at once, packed one after another in a flat "atlas".

    ``p`` (M, rows, cols) windows at lattice offsets ``i0`` (M, 2), each in one of ``n_groups`` groups.
    Returns the flat danger atlas, each group's canvas (lattice lo ix, iy, width, height) and its
    start in the atlas.  One bincount per sum for every group keeps the cost off the Python side.
    """
    m, rows, cols = p.shape
    lo = np.full((n_groups, 2), np.iinfo(np.int64).max)
    hi = np.full((n_groups, 2), np.iinfo(np.int64).min)
    np.minimum.at(lo, group, i0)
    np.maximum.at(hi, group, i0 + np.array([cols, rows]))
    wh = hi - lo
    size = wh[:, 0] * wh[:, 1]
    start = np.concatenate([[0], np.cumsum(size)[:-1]])
    off = i0 - lo[group]
    w = wh[group, 0]
    flat = (
        start[group][:, None, None]
        + (off[:, 1, None, None] + np.arange(rows)[None, :, None]) * w[:, None, None]
        + off[:, 0, None, None]
        + np.arange(cols)[None, None, :]
    ).ravel()
    pv = p.ravel()
    live = pv > 0
    flat, pv = flat[live], pv[live]
    ones = pv >= _ONE
    q = np.where(ones, 0.0, pv)
    total = int(size.sum())
    c1 = np.bincount(flat, weights=ones, minlength=total)
    log0 = np.bincount(flat, weights=np.log1p(-q), minlength=total)
    ratio = np.bincount(flat, weights=q / (1.0 - q), minlength=total)
    canvas = np.concatenate([lo, wh], axis=1)
    return _danger_from_sums(c1, log0, ratio), canvas, start


def danger_map(batch: VehicleBatch, cfg: DangerConfig | None = None, keep_grid: bool = False) -> DangerMapResult:
    """The danger map at every prediction horizon up to ``map_max_horizon_s``, and the crashes it predicts."""
    cfg = cfg or DangerConfig()
    hz_idx = np.nonzero(batch.horizons <= cfg.map_max_horizon_s + 1e-9)[0]
    hz = batch.horizons[hz_idx]
    k = len(hz)
    peak = np.zeros(k)
    peak_xy = np.full((k, 2), np.nan)
    c = cfg.cell_m
    n = len(batch)
    if n < 2 or k == 0:
        return DangerMapResult(hz, peak, peak_xy)
    # Candidates of every horizon, grouped by overlap; all rasterised and blurred in one batch.
    # Danger needs two vehicles likely on one cell: beyond candidate_sigmas a vehicle's occupancy is
    # below a few per cent, so only vehicles whose such boxes overlap another's are mapped.
    shift = batch.pred_mean[:, hz_idx] - batch.pos[:, None, :]  # (N, K, 2)
    cov_k = batch.pred_cov[:, hz_idx]  # (N, K, 2, 2)
    sig = np.sqrt(np.maximum(np.stack([cov_k[..., 0, 0], cov_k[..., 1, 1]], axis=-1), 0.0))  # (N, K, 2)
    reach = cfg.candidate_sigmas * sig
    lo = (batch.footprint.min(axis=1)[:, None, :] + shift - reach).transpose(1, 0, 2)  # (K, N, 2)
    hi = (batch.footprint.max(axis=1)[:, None, :] + shift + reach).transpose(1, 0, 2)
    cand_k, owner_all, group_all = _groups(lo, hi)
    if len(owner_all) == 0:
        return DangerMapResult(hz, peak, peak_xy)
    n_groups = int(group_all.max()) + 1
    group_hz = np.zeros(n_groups, dtype=np.int64)
    group_hz[group_all] = cand_k
    fp_all = batch.footprint[owner_all] + shift[owner_all, cand_k][:, None, :]
    cov_all = cov_k[owner_all, cand_k]
    p, i0 = occupancy_windows(fp_all, cov_all, cfg)
    danger, canvas, start = _atlas(p, i0, group_all, n_groups)
    # Peak of each group (segments of the atlas), then of each horizon.
    gmax = np.maximum.reduceat(danger, start)
    for g in np.argsort(-gmax):
        kk = group_hz[g]
        if gmax[g] > peak[kk]:
            peak[kk] = gmax[g]
            w = canvas[g, 2]
            r, col = divmod(int(np.argmax(danger[start[g] : start[g] + w * canvas[g, 3]])), int(w))
            peak_xy[kk] = (canvas[g, :2] + np.array([col, r]) + 0.5) * c
    preds: dict[tuple[int, int], CrashPrediction] = {}
    _, rows, cols = p.shape
    for g in np.nonzero(gmax >= cfg.crash_danger)[0]:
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
            lr = lo_idx[1] + rr - i0[sel, 1]
            lc = lo_idx[0] + cc - i0[sel, 0]
            inside = (lr >= 0) & (lr < rows) & (lc >= 0) & (lc < cols)
            occ = np.zeros(len(sel))
            occ[inside] = p[sel[inside], lr[inside], lc[inside]]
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


def _refine_contacts(batch: VehicleBatch, preds: list[CrashPrediction], steps: int = 32) -> None:
    """Time and place of the first contact of the predicted mean footprints, between the horizons.

    The horizons are coarse (a crash found at 1.5 s may begin at 0.9 s, 20 m before the overlap
    seen at 1.5 s), so the mean trajectories are interpolated finely up to the horizon and the
    first touching step gives ``contact_s`` and the location (midway between the two centres).
    All predictions at once: one gap computation over (predictions x steps) footprint pairs.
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
    touch = quad_distance(fa, fb) <= 0.0  # (P, S)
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
