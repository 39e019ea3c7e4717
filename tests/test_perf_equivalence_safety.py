"""The per-frame hot paths give exactly (bit for bit) the numbers of their plain formulations.

The safety measures, the danger map and the kinematics were made cheaper per frame by computing
the same floating-point operations in fewer, larger array operations (dense tables instead of
gathered pair lists, both IMM modes in one batch, one scatter instead of a loop, ...).  Each test
here keeps the plain formulation as the reference and checks equality, not closeness: the
thresholds downstream (alerts, argmax of the danger) must see the very same numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from kin_reference import _full_mats

from service.danger_config import DangerConfig
from service.danger_map import _close_pairs, _groups, danger_map
from service.gaps import pair_gaps, quad_distance
from service.kinematics import KinematicsConfig, RoadKinematics, _kf_step, _unique_steps
from service.safety import VehicleBatch, _ray_hits, box_footprint, inside_convex, pair_measures, swept_ttc


def _scene(rng: np.random.Generator, n: int, spread: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """Footprints (n, 4, 2) of mixed headings and sizes, velocities (n, 2); some touching, some far."""
    pos = rng.uniform(0, spread, (n, 2))
    pos[: n // 4] = pos[n // 4 : 2 * (n // 4)] + rng.normal(0, 1.5, (n // 4, 2))  # close neighbours
    heading = rng.choice([0.0, np.pi / 2, np.pi], n) + rng.normal(0, 0.2, n)
    fp = np.stack(
        [box_footprint(p, rng.uniform(3.5, 6), rng.uniform(1.6, 2.2), h) for p, h in zip(pos, heading, strict=True)]
    )
    vel = np.stack([np.cos(heading), np.sin(heading)], 1) * rng.uniform(0, 30, (n, 1))
    vel[rng.random(n) < 0.1] = 0.0
    return fp, vel


def _ray_hits_ref(verts: np.ndarray, w: np.ndarray, poly: np.ndarray) -> np.ndarray:
    def cross2(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    a = poly[:, None, :, :]
    e = np.roll(poly, -1, axis=1)[:, None, :, :] - a
    p = verts[:, :, None, :]
    ww = w[:, None, None, :]
    denom = cross2(ww, e)
    ap = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross2(ap, e) / denom
        s = cross2(ap, ww) / denom
    ok = (np.abs(denom) > 1e-12) & (t >= 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
    return np.where(ok, t, np.inf).min(axis=(1, 2))


def _swept_ttc_ref(fp: np.ndarray, v: np.ndarray, gap: np.ndarray, cfg: DangerConfig) -> np.ndarray:
    """Every pre-test on the list of pairs i < j, then the 32 ray tests in both directions."""
    n = len(fp)
    out = np.full((n, n), np.inf)
    i, j = np.triu_indices(n, k=1)
    w = v[j] - v[i]
    wn = np.linalg.norm(w, axis=1)
    g = gap[i, j]
    ctr = fp.mean(axis=1)
    rel = fp - ctr[:, None, :]
    rad = np.sqrt((rel**2).sum(axis=2).max(axis=1))
    d = ctr[j] - ctr[i]
    along = d[:, 0] * w[:, 0] + d[:, 1] * w[:, 1]
    quick = (wn > cfg.min_closing_mps) & (g <= wn * cfg.ttc_horizon_s) & (g > 0)
    quick &= (along < 0) | ((d**2).sum(axis=1) <= (rad[i] + rad[j]) ** 2)
    cand = quick.copy()
    q = np.nonzero(quick)[0]
    if len(q):
        nx, ny = -w[q, 1] / wn[q], w[q, 0] / wn[q]
        ri, rj = rel[i[q]], rel[j[q]]
        ext_i = np.abs(ri[:, :, 0] * nx[:, None] + ri[:, :, 1] * ny[:, None]).max(axis=1)
        ext_j = np.abs(rj[:, :, 0] * nx[:, None] + rj[:, :, 1] * ny[:, None]).max(axis=1)
        cand[q] = np.abs(d[q, 0] * nx + d[q, 1] * ny) <= ext_i + ext_j + 1e-9
    ttc = np.full(len(i), np.inf)
    if np.any(cand):
        ci, cj, cw = i[cand], j[cand], w[cand]
        tt = np.minimum(_ray_hits_ref(fp[cj], cw, fp[ci]), _ray_hits_ref(fp[ci], -cw, fp[cj]))
        ttc[cand] = np.where(tt <= cfg.ttc_horizon_s, tt, np.inf)
    touch = g <= 0
    if np.any(touch):
        r = d[touch]
        approach = np.einsum("pk,pk->p", r, w[touch]) < -cfg.min_closing_mps * np.linalg.norm(r, axis=1)
        ttc[touch] = np.where(approach, 0.0, np.inf)
    out[i, j] = ttc
    out[j, i] = ttc
    return out


@pytest.mark.parametrize("seed", range(6))
def test_swept_ttc_and_ray_hits_are_the_pairwise_formulation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cfg = DangerConfig()
    fp, vel = _scene(rng, 25 + 10 * seed)
    gap = quad_distance(fp[:, None], fp[None, :])
    np.testing.assert_array_equal(swept_ttc(fp, vel, gap, cfg), _swept_ttc_ref(fp, vel, gap, cfg))
    p = len(fp)
    w = rng.normal(0, 10, (p, 2))
    poly = fp[rng.permutation(p)]
    np.testing.assert_array_equal(_ray_hits(fp, w, poly), _ray_hits_ref(fp, w, poly))


def test_swept_ttc_uses_the_upper_triangle_of_an_asymmetric_gap_table() -> None:
    rng = np.random.default_rng(11)
    cfg = DangerConfig()
    fp, vel = _scene(rng, 30, spread=20.0)
    gap = np.abs(rng.normal(2.0, 3.0, (30, 30)))
    gap[rng.random((30, 30)) < 0.1] = 0.0
    np.testing.assert_array_equal(swept_ttc(fp, vel, gap, cfg), _swept_ttc_ref(fp, vel, gap, cfg))


def _inside_convex_ref(fp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    def cross2(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    area2 = cross2(fp[:, 1] - fp[:, 0], fp[:, 2] - fp[:, 0]) + cross2(fp[:, 2] - fp[:, 0], fp[:, 3] - fp[:, 0])
    sgn = np.where(area2 >= 0, 1.0, -1.0)
    extra = (1,) * (x.ndim - 1)
    ok = None
    for k in range(4):
        a, b = fp[:, k], fp[:, (k + 1) % 4]
        ax, ay = a[:, 0].reshape(-1, *extra), a[:, 1].reshape(-1, *extra)
        ex, ey = (b[:, 0] - a[:, 0]).reshape(-1, *extra), (b[:, 1] - a[:, 1]).reshape(-1, *extra)
        c = (ex * (y - ay) - ey * (x - ax)) * sgn.reshape(-1, *extra) >= 0
        ok = c if ok is None else ok & c
    return ok


def test_inside_convex_is_the_signed_area_test_on_a_lattice_with_points_on_the_edges() -> None:
    rng = np.random.default_rng(3)
    fp, _ = _scene(rng, 40, spread=10.0)
    fp = np.round(fp * 4) / 4  # corners on the lattice: many cell centres exactly on edges
    fp[::2] = fp[::2, ::-1]  # both windings
    g = np.arange(-8, 60) * 0.25
    x, y = g[None, :, None] + 0.125 * (rng.random() < 0.5), g[None, None, :]
    x, y = np.broadcast_to(x, (40, len(g), 1)), np.broadcast_to(y, (40, 1, len(g)))
    np.testing.assert_array_equal(inside_convex(fp, x, y), _inside_convex_ref(fp, x, y))
    np.testing.assert_array_equal(inside_convex(fp, y, x), _inside_convex_ref(fp, y, x))


def _groups_ref(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The union-find over every overlapping pair of boxes, without the fast path for disjoint pairs."""
    n = lo.shape[1]
    lx, ly, hx, hy = lo[..., 0], lo[..., 1], hi[..., 0], hi[..., 1]
    ov = (lx[:, :, None] <= hx[:, None, :]) & (lx[:, None, :] <= hx[:, :, None])
    ov &= (ly[:, :, None] <= hy[:, None, :]) & (ly[:, None, :] <= hy[:, :, None])
    kk, a, b = np.nonzero(np.triu(ov, k=1))
    u, v = kk * n + a, kk * n + b
    nodes = np.unique(np.concatenate([u, v]))
    parent = {x: x for x in nodes.tolist()}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for x, y in zip(u.tolist(), v.tolist(), strict=True):
        rx, ry = find(x), find(y)
        if rx != ry:
            parent[rx] = ry
    _, labels = np.unique(np.array([find(x) for x in nodes.tolist()]), return_inverse=True)
    return nodes // n, nodes % n, labels.reshape(-1).astype(np.int64)


@pytest.mark.parametrize("size", [0.5, 3.0, 12.0])
def test_groups_fast_path_for_disjoint_pairs_labels_as_the_union_find(size: float) -> None:
    rng = np.random.default_rng(int(size * 10))
    for _ in range(20):
        lo = rng.uniform(0, 100, (4, 30, 2))
        hi = lo + rng.uniform(0.1, size, (4, 30, 2))
        # (sure positions: close pairs are the overlapping boxes)
        got, ref = _groups(_close_pairs(lo, hi, np.zeros_like(lo), 2.0)), _groups_ref(lo, hi)
        for g, r in zip(got, ref, strict=True):
            np.testing.assert_array_equal(g, r)


def test_pair_gaps_both_directions_in_one_batch_keep_every_pair_apart() -> None:
    rng = np.random.default_rng(5)
    fp, _ = _scene(rng, 40, spread=15.0)
    i, j = np.triu_indices(40, k=1)
    single = np.array([pair_gaps(fp[a : a + 1], fp[b : b + 1])[0] for a, b in zip(i[:200], j[:200], strict=True)])
    np.testing.assert_array_equal(pair_gaps(fp[i[:200]], fp[j[:200]]), single)


def _batch(rng: np.random.Generator, n: int) -> VehicleBatch:
    fp, vel = _scene(rng, n, spread=3.0 * n)
    pos = fp.mean(axis=1)
    return VehicleBatch.from_kinematics(np.arange(1, n + 1) * 7, pos, vel, fp, horizons=(0.12, 0.24, 0.5, 1.0, 1.5))


@pytest.mark.parametrize("n", [8, 24, 45])
def test_danger_map_and_pair_measures_are_deterministic_and_keep_grid_agrees(n: int) -> None:
    """The overlap-only pair canvases give the general canvases' numbers (peak, where, predictions)."""
    rng = np.random.default_rng(n)
    b = _batch(rng, n)
    fast, full = danger_map(b), danger_map(b, keep_grid=True)
    np.testing.assert_array_equal(fast.peak, full.peak)
    np.testing.assert_array_equal(fast.peak_xy, full.peak_xy)
    assert [(p.pair, p.horizon_s, p.danger, p.location, p.contact_s) for p in fast.predictions] == [
        (p.pair, p.horizon_s, p.danger, p.location, p.contact_s) for p in full.predictions
    ]
    a, c = pair_measures(b), pair_measures(b)
    for name in ("gap", "ttc", "drac", "closing", "angle", "headway", "leader"):
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name))


def test_unique_steps_is_numpy_unique() -> None:
    rng = np.random.default_rng(0)
    h = np.array([0.0, 0.12, 0.24, 0.5, 1.0, 1.5, 2.0])
    cases = [
        np.full(12, 0.04),
        (np.zeros(9)[:, None] + h).reshape(-1),  # a prediction: same horizons for every vehicle
        (rng.choice([0.0, 0.04], 9)[:, None] + h).reshape(-1),  # a coasting vehicle among them
        np.tile(h[::-1], 5),  # repeated but not increasing
        rng.uniform(0, 1, 14),
    ]
    for d in cases:
        for period in (None, 7):
            u, inv = _unique_steps(d, period)
            ru, rinv = np.unique(d, return_inverse=True)
            np.testing.assert_array_equal(u, ru)
            np.testing.assert_array_equal(inv, rinv.reshape(-1))


def _imm_reference(kin: RoadKinematics, ids: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IMM prediction mode by mode (one Gaussian prediction each), then the moment-matched mixture."""
    c = kin.config
    slots = kin._lookup(ids)
    n, nh = len(slots), len(h)
    he = (kin._t_now - kin._t[slots])[:, None] + h[None, :]
    quiet, jerk = c.imm_densities()
    F4, Q4 = _full_mats(he.reshape(-1), 2, quiet)
    F0, Q0 = np.zeros((len(F4), 6, 6)), np.zeros((len(F4), 6, 6))
    F0[:, :4, :4], Q0[:, :4, :4] = F4, Q4
    first = kin._n[slots] < 2
    means, covs = [], []
    for j, (F, Q) in enumerate(((F0, Q0), _full_mats(he.reshape(-1), 3, jerk))):
        xj = np.where(first[:, None], kin._x[slots], kin._xm[slots, j])
        Pj = np.where(first[:, None, None], kin._P[slots], kin._Pm[slots, j])
        m, cv = RoadKinematics._gauss_predict(xj, Pj, F, Q, n, nh)
        means.append(m)
        covs.append(cv)
    mu = np.where(first[:, None], np.array([1.0, 0.0]), kin._mu[slots])[:, None, :, None]
    M = np.stack(means, 2)
    mean = (mu * M).sum(2)
    d = M - mean[:, :, None, :]
    cov = (mu[..., None] * (np.stack(covs, 2) + d[..., :, None] * d[..., None, :])).sum(2)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


@pytest.mark.parametrize("n", [1, 2, 20])
def test_imm_both_modes_in_one_batch_match_the_mode_by_mode_filter(n: int) -> None:
    """Update and prediction of the IMM, modes batched together, against the per-mode reference.

    Irregular steps, per-vehicle noise, coasting vehicles, an outlier; a single vehicle too (numpy sums a
    multi-operand einsum in another order over a length-1 batch axis).
    """
    rng = np.random.default_rng(2)
    kin = RoadKinematics(KinematicsConfig(model="imm"))
    ref = RoadKinematics(KinematicsConfig(model="imm"))
    ids = np.arange(1, n + 1)
    pos = rng.uniform(0, 100, (n, 2))
    vel = rng.normal(0, 15, (n, 2))
    h = np.array([0.0, 0.12, 0.5, 1.5])
    for f in range(40):
        t = 0.04 * f + rng.uniform(-0.004, 0.004)
        seen = (rng.random(n) > 0.15) | (n == 1)  # some coast: their steps and horizons differ
        xy = pos + vel * t + rng.normal(0, 0.1, (n, 2))
        if f == 25:
            xy[0] += 8.0  # an outlier (gated, then a jump)
        std = rng.uniform(0.1, 0.6, (n, 2))
        kin.update(ids[seen], t, xy[seen], meas_std=std[seen])
        # the reference: the same filter state, advanced mode by mode with `_kf_step` per mode
        _imm_update_reference(ref, ids[seen], t, xy[seen], std[seen])
        np.testing.assert_array_equal(kin._x, ref._x)
        np.testing.assert_array_equal(kin._P, ref._P)
        np.testing.assert_array_equal(kin._mu, ref._mu)
        if f > 2:
            got = kin.predict(h, ids)
            want = _imm_reference(ref, ids, h)
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])


def _imm_update_reference(kin: RoadKinematics, ids: np.ndarray, t: float, xy: np.ndarray, std: np.ndarray) -> None:
    """`RoadKinematics.update` with the IMM cycle run one mode at a time."""
    orig = kin._imm_step

    def per_mode(slots, dt, z, R):
        c = kin.config
        n = slots.size
        stay0, stay1 = np.exp(-dt / c.imm_steady_time_s), np.exp(-dt / c.imm_maneuver_time_s)
        Pi = np.empty((n, 2, 2))
        Pi[:, 0, 0], Pi[:, 0, 1], Pi[:, 1, 0], Pi[:, 1, 1] = stay0, 1 - stay0, 1 - stay1, stay1
        mu, xm, Pm = kin._mu[slots], kin._xm[slots], kin._Pm[slots]
        cbar = np.einsum("ni,nij->nj", mu, Pi)
        w = mu[:, :, None] * Pi / cbar[:, None, :]
        x0 = np.einsum("nij,nis->njs", w, xm)
        d = xm[:, :, None, :] - x0[:, None, :, :]
        P0 = np.einsum("nij,nist->njst", w, Pm) + np.einsum("nijs,nijt->njst", w[..., None] * d, d)
        quiet, jerk = c.imm_densities()
        F4, Q4 = _full_mats(dt, 2, quiet)
        F0, Q0 = np.zeros((n, 6, 6)), np.zeros((n, 6, 6))
        F0[:, :4, :4], Q0[:, :4, :4] = F4, Q4
        xs, Ps, ll, d2s = [], [], [], []
        for j, (F, Q) in enumerate(((F0, Q0), _full_mats(dt, 3, jerk))):
            xn, Pn, _, _, lj, d2j = _kf_step(x0[:, j], P0[:, j], F, Q, z, R, c.gate_chi2)
            xs.append(xn)
            Ps.append(Pn)
            ll.append(lj)
            d2s.append(d2j)
        L = np.stack(ll, 1)
        L = np.exp(L - L.max(axis=1, keepdims=True))
        mu_new = cbar * L
        mu_new /= mu_new.sum(axis=1, keepdims=True)
        mu_new = np.clip(mu_new, 1e-6, 1.0)
        mu_new /= mu_new.sum(axis=1, keepdims=True)
        X, PP = np.stack(xs, 1), np.stack(Ps, 1)
        jump = kin._jumps(slots, np.minimum(d2s[0], d2s[1]))
        if np.any(jump):
            X[jump], PP[jump] = kin._anchor(X[jump], PP[jump], z[jump, None, :], R[jump, None])
        x = np.einsum("nj,njs->ns", mu_new, X)
        dx = X - x[:, None, :]
        P = np.einsum("nj,njst->nst", mu_new, PP + dx[..., :, None] * dx[..., None, :])
        kin._xm[slots], kin._Pm[slots], kin._mu[slots] = X, PP, mu_new
        kin._x[slots], kin._P[slots] = x, 0.5 * (P + np.swapaxes(P, -1, -2))

    kin._imm_step = per_mode
    try:
        kin.update(ids, t, xy, meas_std=std)
    finally:
        kin._imm_step = orig
