"""The cheaper per-frame danger stage gives the same numbers, PET events and alerts as before.

`pair_measures` and its helpers, `PetTracker.update`, `pair_gaps` and `EventEngine.step` were made
cheaper for a few tens of vehicles (fewer numpy calls on tiny arrays, shared per-frame geometry,
one exact-gap batch instead of two, flat grid indices, vectorised per-pair bookkeeping).  The
versions from before are frozen below (``_ref_*``, ``_Ref*``) and every test compares old and new
on random and traffic-like frames: equal arrays (NaN and inf where they were), equal event lists,
equal alerts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from test_events import crossing, near_miss, oncoming_overlap, pile_up, rear_end, steady
from test_events import make_batch as scripted_batch

from service.danger import FrameMeasures
from service.danger_config import DangerConfig
from service.danger_map import danger_map
from service.events import KMH, MAX_SWEEP_S, EventEngine, _overlap_fraction, _Sustain, _Vehicle, conflict_type
from service.gaps import _NEXT, _touching, pair_gaps, pairwise_gaps
from service.safety import (
    _NEXT4,
    DENSE_GAPS_MAX,
    NEAR_GAP_M,
    PairMeasures,
    PetEvent,
    PetTracker,
    VehicleBatch,
    _cross2,
    angle_between,
    box_footprint,
    headings,
    near_gaps,
    pair_measures,
    raster_cells,
    swept_ttc,
    time_headway,
)
from service.schemas import Alert

# --------------------------------------------------------------------------------------------
# The versions from before (frozen copies)
# --------------------------------------------------------------------------------------------


def _ref_centres(fp: np.ndarray) -> np.ndarray:
    return fp.mean(axis=1)


def _ref_headings(batch: VehicleBatch, min_speed_mps: float = 0.5) -> np.ndarray:
    """Unit heading per vehicle: the velocity direction, or the footprint's long axis (towards +x) when slow."""
    n = len(batch)
    if n == 0:
        return np.zeros((0, 2))
    fp = batch.footprint
    e1, e2 = fp[:, 1] - fp[:, 0], fp[:, 2] - fp[:, 1]
    long_axis = np.where((np.linalg.norm(e1, axis=1) >= np.linalg.norm(e2, axis=1))[:, None], e1, e2)
    long_axis = long_axis * np.where(long_axis[:, :1] < 0, -1.0, 1.0)
    sp = np.linalg.norm(batch.vel, axis=1)
    d = np.where((sp >= min_speed_mps)[:, None], batch.vel, long_axis)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(norm > 0, norm, 1.0)


def _ref_ray_hits(verts: np.ndarray, w: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Earliest t >= 0 at which points ``verts + t·w`` (P, 4, 2) cross an edge of ``poly`` (P, 4, 2); inf if never."""
    # On x and y components apart ([P, vertex, edge] where both appear): the same products as the
    # 2-vectors' cross products, without slicing 4-D arrays.
    ax, ay = poly[:, :, 0], poly[:, :, 1]  # edge starts (P, 4)
    ex, ey = ax[:, _NEXT4] - ax, ay[:, _NEXT4] - ay  # edge vectors
    wx, wy = w[:, 0:1], w[:, 1:2]
    denom = (wx * ey - wy * ex)[:, None, :]  # (P, 1, 4 edges)
    apx = ax[:, None, :] - verts[:, :, 0, None]  # (P, 4 verts, 4 edges)
    apy = ay[:, None, :] - verts[:, :, 1, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (apx * ey[:, None, :] - apy * ex[:, None, :]) / denom
        s = (apx * wy[:, :, None] - apy * wx[:, :, None]) / denom
    ok = (np.abs(denom) > 1e-12) & (t >= 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
    return np.where(ok, t, np.inf).min(axis=(1, 2))


def _ref_swept_ttc(
    footprints: np.ndarray, vel: np.ndarray, gap: np.ndarray, cfg: DangerConfig | None = None
) -> np.ndarray:
    """Exact constant-velocity time to first contact between translating footprints, all pairs (N, N).

    Two translating convex quadrangles first touch where a vertex of one meets an edge of the
    other, so the TTC is the earliest of the 32 vertex-ray/edge crossings (relative motion).
    Pairs already in contact get 0 when their centres approach and inf otherwise; pairs that do
    not close, or would meet only after ``ttc_horizon_s``, get inf.
    """
    cfg = cfg or DangerConfig()
    fp = np.asarray(footprints, dtype=np.float64)
    v = np.asarray(vel, dtype=np.float64)
    n = len(fp)
    out = np.full((n, n), np.inf)
    if n < 2:
        return out
    g = np.asarray(gap, dtype=np.float64)
    # The pre-tests on dense (N, N) tables, [i, j] for j relative to i (the same numbers as on the
    # list of pairs i < j, cheaper to build than gathered); only the upper triangle is used.
    vx, vy = v[:, 0], v[:, 1]
    wx, wy = vx[None, :] - vx[:, None], vy[None, :] - vy[:, None]  # motion of j relative to i
    wn = np.sqrt(wx * wx + wy * wy)
    # Only pairs that could meet within the horizon need the 32 ray tests: closing fast enough, and
    # the relative path sweeping one footprint over the other.  Across the relative motion nothing
    # changes, so the footprints' extents projected on its normal must overlap (a separating axis).
    ctr = _ref_centres(fp)
    rel = fp - ctr[:, None, :]  # corners about the centre
    rad = np.sqrt((rel**2).sum(axis=2).max(axis=1))
    dx, dy = ctr[None, :, 0] - ctr[:, None, 0], ctr[None, :, 1] - ctr[:, None, 1]
    along = dx * wx + dy * wy
    quick = (wn > cfg.min_closing_mps) & (g <= wn * cfg.ttc_horizon_s) & (g > 0)
    quick &= (along < 0) | (dx**2 + dy**2 <= (rad[:, None] + rad[None, :]) ** 2)
    qi, qj = np.nonzero(np.triu(quick, k=1))
    if len(qi):
        qw, qd = wn[qi, qj], np.stack([dx[qi, qj], dy[qi, qj]], axis=1)
        nx, ny = -wy[qi, qj] / qw, wx[qi, qj] / qw
        ri, rj = rel[qi], rel[qj]
        ext_i = np.abs(ri[:, :, 0] * nx[:, None] + ri[:, :, 1] * ny[:, None]).max(axis=1)
        ext_j = np.abs(rj[:, :, 0] * nx[:, None] + rj[:, :, 1] * ny[:, None]).max(axis=1)
        cand = np.abs(qd[:, 0] * nx + qd[:, 1] * ny) <= ext_i + ext_j + 1e-9
        ci, cj = qi[cand], qj[cand]
        if len(ci):
            cw = np.stack([wx[ci, cj], wy[ci, cj]], axis=1)
            # j's corners against i's edges, then i's against j's: one batch, rows independent.
            a, b = np.concatenate([cj, ci]), np.concatenate([ci, cj])
            t12 = _ref_ray_hits(fp[a], np.concatenate([cw, -cw]), fp[b])
            tt = np.minimum(t12[: len(ci)], t12[len(ci) :])
            out[ci, cj] = out[cj, ci] = np.where(tt <= cfg.ttc_horizon_s, tt, np.inf)
    # In contact already: collision course only if the centres still approach.
    ti, tj = np.nonzero(np.triu(g <= 0, k=1))
    if len(ti):
        rel = np.stack([dx[ti, tj], dy[ti, tj]], axis=1)
        w = np.stack([wx[ti, tj], wy[ti, tj]], axis=1)
        approach = np.einsum("pk,pk->p", rel, w) < -cfg.min_closing_mps * np.linalg.norm(rel, axis=1)
        out[ti, tj] = out[tj, ti] = np.where(approach, 0.0, np.inf)
    return out


def _ref_time_headway(
    batch: VehicleBatch, heading: np.ndarray, cfg: DangerConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Time gap from each follower (row) to each vehicle ahead of it in its lane (column), and the leader.

    "Ahead in its lane": along the follower's heading the other footprint starts beyond the
    follower's front, and across it the two overlap by at least ``follow_lateral_overlap_m``.
    The time is the follower's time to reach the leader's rear at its current speed.  Inf where
    it does not apply or the follower is slower than ``headway_min_speed_kmh``.
    """
    cfg = cfg or DangerConfig()
    n = len(batch)
    hw = np.full((n, n), np.inf)
    leader = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return hw, leader
    d = heading  # (N, 2)
    nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
    fp = batch.footprint
    # projections of every footprint (j) on every vehicle's axes (i): (N_i, N_j, 4)
    # (N_j·4, 2) @ (2, N_i) -> (N_j, 4, N_i): one matmul instead of an einsum
    pts = fp.reshape(-1, 2)
    lon = (pts @ d.T).reshape(n, 4, n)
    lat = (pts @ nrm.T).reshape(n, 4, n)
    lon_min, lon_max = lon.min(axis=1).T, lon.max(axis=1).T  # [i, j]
    lat_min, lat_max = lat.min(axis=1).T, lat.max(axis=1).T
    own_front = np.diagonal(lon_max)[:, None]
    own_lat_min, own_lat_max = np.diagonal(lat_min)[:, None], np.diagonal(lat_max)[:, None]
    lat_overlap = np.minimum(lat_max, own_lat_max) - np.maximum(lat_min, own_lat_min)
    gap = lon_min - own_front
    ahead = (gap >= 0) & (lat_overlap >= cfg.follow_lateral_overlap_m)
    np.fill_diagonal(ahead, False)
    fast = batch.speed >= cfg.headway_min_speed_kmh / KMH
    ok = ahead & fast[:, None]
    with np.errstate(divide="ignore"):
        hw = np.where(ok, gap / np.maximum(batch.speed, 1e-9)[:, None], np.inf)
    has = np.isfinite(hw).any(axis=1)
    leader = np.where(has, np.argmin(hw, axis=1), -1)
    return hw, leader


def _ref_set_exact_gaps(gap: np.ndarray, exact: np.ndarray, fp: np.ndarray, i: np.ndarray, j: np.ndarray) -> None:
    """Write the exact gaps of pairs (i[k], j[k]) into the symmetric ``gap`` table and mark them exact."""
    if len(i):
        g = _ref_pair_gaps(fp[i], fp[j])
        gap[i, j] = gap[j, i] = g
        exact[i, j] = exact[j, i] = True


def _ref_near_gaps(footprints: np.ndarray, near_m: float = NEAR_GAP_M) -> tuple[np.ndarray, np.ndarray]:
    """Footprint gaps (N, N), exact for pairs whose bounding boxes are within ``near_m``, else a lower bound.

    The bound is the distance between the two bounding boxes (a footprint lies inside its box).
    Returns (gaps, exact mask).  All pairs exactly cost a dense (4N, 4N) table; most pairs of a
    busy frame are tens of metres apart, where no measure needs more than the bound.
    """
    fp = np.asarray(footprints, dtype=np.float64)
    n = len(fp)
    lo, hi = fp.min(axis=1), fp.max(axis=1)
    gap = np.zeros((n, n))
    for k in (0, 1):  # squared box separation along x, then y
        d = np.maximum(lo[None, :, k] - hi[:, None, k], lo[:, None, k] - hi[None, :, k])
        np.maximum(d, 0.0, out=d)
        d *= d
        gap += d
    np.sqrt(gap, out=gap)
    exact = gap <= near_m
    i, j = np.nonzero(np.triu(exact, k=1))
    _ref_set_exact_gaps(gap, exact, fp, i, j)
    np.fill_diagonal(gap, 0.0)
    return gap, exact


def _ref_pair_measures(
    batch: VehicleBatch, cfg: DangerConfig | None = None, gaps: np.ndarray | None = None
) -> PairMeasures:
    """Every surrogate safety measure that needs only the current frame, all pairs at once.

    Without ``gaps``, beyond DENSE_GAPS_MAX vehicles, the gaps are exact for pairs within NEAR_GAP_M
    (contact and prediction tests), for pairs on a collision course (DRAC) and for each vehicle and
    its leader (headway); elsewhere ``gap`` is a lower bound (``gap_exact`` False) and
    `PairMeasures.exact_gap` gives the exact value on demand.
    """
    cfg = cfg or DangerConfig()
    n = len(batch)
    exact = None
    if gaps is None and n <= DENSE_GAPS_MAX:
        gap = pairwise_gaps(batch.footprint)  # few vehicles: the dense table is the cheaper
    elif gaps is None:
        gap, exact = _ref_near_gaps(batch.footprint, max(NEAR_GAP_M, cfg.contact_gap_m))
    else:
        gap = np.asarray(gaps, dtype=np.float64)
    if gap.shape != (n, n):
        raise ValueError(f"gaps: expected shape ({n}, {n}), got {gap.shape}")
    # TTC needs the gap only to skip pairs that cannot meet within its horizon or touch already: a
    # lower bound skips fewer, and the exact contact time of those is beyond the horizon anyway.
    ttc = _ref_swept_ttc(batch.footprint, batch.vel, gap, cfg)
    px, py, vx, vy = batch.pos[:, 0], batch.pos[:, 1], batch.vel[:, 0], batch.vel[:, 1]
    dpx, dpy = px[None, :] - px[:, None], py[None, :] - py[:, None]  # [i, j] = j - i
    dvx, dvy = vx[None, :] - vx[:, None], vy[None, :] - vy[:, None]
    dist = np.sqrt(dpx**2 + dpy**2)
    with np.errstate(divide="ignore", invalid="ignore"):
        closing = np.where(dist > 0, -(dpx * dvx + dpy * dvy) / dist, 0.0)
    head = _ref_headings(batch)
    angle = np.degrees(np.arccos(np.clip(head @ head.T, -1.0, 1.0)))
    hw, leader = _ref_time_headway(batch, head, cfg)
    if exact is not None:
        # DRAC and the conflict records need the pairs on a collision course exactly, and close
        # following reports each vehicle's gap to its leader every frame: both sets in one batch.
        ci, cj = np.nonzero(np.triu(np.isfinite(ttc) & ~exact, k=1))
        f = np.nonzero(leader >= 0)[0]
        f = f[~(exact[f, leader[f]] | np.isfinite(ttc[f, leader[f]]))]  # not exact yet, nor in the first set
        _ref_set_exact_gaps(gap, exact, batch.footprint, np.concatenate([ci, f]), np.concatenate([cj, leader[f]]))
    with np.errstate(divide="ignore", invalid="ignore"):
        # DRAC = v_c² / (2 gap) with v_c = gap / TTC the mean closing speed until contact.
        drac = np.where(np.isfinite(ttc) & (ttc > 0), gap / (2.0 * ttc**2), np.nan)
    return PairMeasures(
        gap=gap,
        ttc=ttc,
        drac=drac,
        closing=closing,
        delta_v=np.sqrt(dvx**2 + dvy**2),
        angle=angle,
        headway=hw,
        leader=leader,
        heading=head,
        gap_exact=exact,
        footprint=batch.footprint,
    )


def _ref_raster_cells(footprints: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells of a lattice (size ``cell``, origin 0) whose centres lie inside each convex footprint.

    Returns (owner index, ix, iy) flat arrays.  Vectorised over vehicles: each looks at its own
    bounding window, all windows padded to the largest.
    """
    fp = np.asarray(footprints, dtype=np.float64)
    n = len(fp)
    if n == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    lo = np.floor(fp.min(axis=1) / cell).astype(np.int64)  # (N, 2)
    hi = np.ceil(fp.max(axis=1) / cell).astype(np.int64)
    size = (hi - lo).max(axis=0) + 1
    gx = lo[:, 0:1] + np.arange(size[0])[None, :]  # (N, wx)
    gy = lo[:, 1:2] + np.arange(size[1])[None, :]
    cx = ((gx + 0.5) * cell)[:, :, None]  # (N, wx, 1)
    cy = ((gy + 0.5) * cell)[:, None, :]  # (N, 1, wy)
    inside = _ref_inside_convex(fp, cx, cy)
    owner, a, b = np.nonzero(inside)
    return owner, gx[owner, a], gy[owner, b]


def _ref_inside_convex(fp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Whether points (x, y) (broadcast to (N, ...)) lie inside convex quadrangles fp (N, 4, 2), either winding."""
    area2 = _cross2(fp[:, 1] - fp[:, 0], fp[:, 2] - fp[:, 0]) + _cross2(fp[:, 2] - fp[:, 0], fp[:, 3] - fp[:, 0])
    sgn = np.where(area2 >= 0, 1.0, -1.0)
    extra = (1,) * (x.ndim - 1)
    # Edge k: (e_x (y - a_y) - e_y (x - a_x)) sgn >= 0.  The winding sign is exact to move into
    # both products, and for finite numbers u - v >= 0 exactly when u >= v, so each edge costs one
    # full-size comparison of two products taken on the (broadcast) small axes.
    a = fp.transpose(1, 2, 0).reshape(4, 2, -1, *extra)  # (4 corners, x/y, N, 1...)
    e = (fp[:, [1, 2, 3, 0]] - fp).transpose(1, 2, 0).reshape(4, 2, -1, *extra) * sgn.reshape(-1, *extra)
    ok = None
    for k in range(4):
        c = np.greater_equal(e[k, 0] * (y - a[k, 1]), e[k, 1] * (x - a[k, 0]))
        if ok is None:
            ok = c
        else:
            ok &= c
    return ok


def _ref_pair_gaps(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Gaps (P,) between quadrangles q1[p] and q2[p] (P, 4, 2): `quad_distance` for a list of pairs, cheaper.

    The 32 vertex-to-edge distances squared in a few (P, 4, 4) passes, and the touching test only for
    the pairs whose bounding boxes overlap (no other pair can touch).
    """
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    if q1.shape != q2.shape or q1.ndim != 3 or q1.shape[1:] != (4, 2):
        raise ValueError(f"pair_gaps: expected two (P, 4, 2) arrays of quadrangles, got {q1.shape} and {q2.shape}")

    def vertex_edge2(v: np.ndarray, q: np.ndarray) -> np.ndarray:
        a = q[:, None, :, :]  # (P, 1, 4 edges, 2)
        ab = q[:, _NEXT][:, None] - a
        d = v[:, :, None, :] - a  # (P, 4 vertices, 4 edges, 2)
        len2 = (ab**2).sum(axis=-1)
        t = np.clip((d * ab).sum(axis=-1) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
        r = d - t[..., None] * ab
        return (r**2).sum(axis=-1).min(axis=(1, 2))

    # Both directions (q1's vertices to q2's edges and back) in one batch: the rows are independent.
    both = vertex_edge2(np.concatenate([q1, q2]), np.concatenate([q2, q1]))
    out = np.sqrt(np.minimum(both[: len(q1)], both[len(q1) :]))
    lo1, hi1, lo2, hi2 = q1.min(axis=1), q1.max(axis=1), q2.min(axis=1), q2.max(axis=1)
    box = np.nonzero(np.all((lo1 <= hi2) & (lo2 <= hi1), axis=1))[0]
    if len(box):
        out[box[_touching(q1[box], q2[box])]] = 0.0
    return out


class _RefPetTracker(PetTracker):
    """PetTracker as it was before (update and _ensure frozen; _alloc unchanged)."""

    def _ensure(self, lo: np.ndarray, hi: np.ndarray) -> None:
        if self._fixed:
            return
        cur_lo = self._i0
        cur_hi = self._i0 + np.array(self._t.shape[::-1]) - 1
        if self._t.size and np.all(lo >= cur_lo) and np.all(hi <= cur_hi):
            return
        new_lo = np.minimum(lo - self.MARGIN, cur_lo) if self._t.size else lo - self.MARGIN
        new_hi = np.maximum(hi + self.MARGIN, cur_hi) if self._t.size else hi + self.MARGIN
        if np.prod(new_hi - new_lo + 1) > self.MAX_CELLS:
            # Restart around the present vehicles rather than grow without bound.
            self._t = np.full((0, 0), -np.inf)
            new_lo, new_hi = lo - self.MARGIN, hi + self.MARGIN
        self._alloc(new_lo, new_hi)

    def update(self, t: float, batch: VehicleBatch, heading: np.ndarray | None = None) -> list[PetEvent]:
        cfg = self.cfg
        if len(batch) == 0:
            return []
        head = _ref_headings(batch) if heading is None else heading
        owner, ix, iy = _ref_raster_cells(batch.footprint, cfg.pet_cell_m)
        if len(owner) == 0:
            return []
        self._ensure(np.array([ix.min(), iy.min()]), np.array([ix.max(), iy.max()]))
        c = ix - self._i0[0]
        r = iy - self._i0[1]
        keep = (r >= 0) & (r < self._t.shape[0]) & (c >= 0) & (c < self._t.shape[1])
        owner, r, c = owner[keep], r[keep], c[keep]
        vid = batch.ids[owner]
        # Read every cell's previous occupant before writing this frame's (simultaneous occupancy is
        # contact, which the gaps report; it is not an encroachment).
        prev_t, prev_id, prev_h = self._t[r, c], self._id[r, c], self._h[r, c]
        dt = t - prev_t
        ok = (prev_id >= 0) & (prev_id != vid) & (dt > 0) & (dt <= cfg.pet_window_s)
        self._t[r, c] = t
        self._id[r, c] = vid
        self._h[r, c] = head[owner].astype(np.float32)  # cast first: a casting scatter is the slow one
        if not np.any(ok):
            return []
        pid, sid, dt, o = prev_id[ok], vid[ok], dt[ok], owner[ok]
        ph, rr, cc = prev_h[ok], r[ok], c[ok]
        order = np.lexsort((dt, sid, pid))  # by pair, then shortest PET first
        pid, sid = pid[order], sid[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = (pid[1:] != pid[:-1]) | (sid[1:] != sid[:-1])
        sel = order[first]
        ang = angle_between(ph[sel].astype(np.float64), head[o[sel]])
        x = (cc[sel] + self._i0[0] + 0.5) * cfg.pet_cell_m
        y = (rr[sel] + self._i0[1] + 0.5) * cfg.pet_cell_m
        return [
            PetEvent(int(a), int(b), float(p), float(g), (float(xx), float(yy)))
            for a, b, p, g, xx, yy in zip(pid[first], sid[first], dt[sel], ang, x, y, strict=True)
        ]


class _RefSustain(_Sustain):
    def prune(self, t: float) -> None:
        self._on = {k: v for k, v in self._on.items() if t - v[1] <= self.grace}


@dataclass
class _RefVehicle(_Vehicle):
    def push(self, t: float, speed: float, vel: np.ndarray, heading: np.ndarray, window: float) -> None:
        self.prev_speed = self.speeds[-1] if self.speeds else None
        self.prev_vel = self.vel
        self.times.append(t)
        self.speeds.append(speed)
        self.last_seen = t
        # Keep only the window; the speed drop rate is against its oldest sample (at least half of it back).
        while len(self.times) > 1 and t - self.times[0] > window + 1e-9:
            self.times.popleft()
            self.speeds.popleft()
        dt = t - self.times[0]
        self.decel = (self.speeds[0] - speed) / dt if dt >= 0.5 * window else 0.0
        self.vel = vel
        if speed > 0.5:
            self.heading = heading


class _RefEngine(EventEngine):
    """EventEngine with the per-frame methods as they were before."""

    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)
        self._timers = _RefSustain(self.cfg.grace_s)

    def step(self, frame: int, t: float, batch: VehicleBatch, measures: FrameMeasures | None = None) -> list[Alert]:
        """Alerts raised or updated by this frame (empty for most frames)."""
        t = float(t)
        if not math.isfinite(t) or t < self._t_last:
            raise ValueError(f"EventEngine.step: t must be finite and non-decreasing, got {t} after {self._t_last}")
        dt = min(t - self._t_last, MAX_SWEEP_S) if math.isfinite(self._t_last) else 0.0
        self._t_last = t
        if measures is None:
            measures = self.analyzer.update(frame, t, batch)
        elif measures.pairs.gap.shape != (len(batch), len(batch)):
            raise ValueError("EventEngine.step: measures do not belong to this batch (pair arrays of another size)")
        cfg = self.cfg
        out: list[Alert] = []
        ids = batch.ids
        n = len(batch)
        index = {int(v): k for k, v in enumerate(ids.tolist())}
        speed = batch.speed
        valid = batch.n_obs >= cfg.min_obs
        self._remember(t, batch)
        pm = measures.pairs

        if n >= 2:
            # Pair tests on the dense (N, N) tables, pairs i < j taken in row order (as triu_indices
            # lists them): cheaper than gathering every pair's values first.
            fast = np.maximum(speed[:, None], speed[None, :]) >= cfg.min_conflict_speed_kmh / KMH
            gate = valid[:, None] & valid[None, :] & fast
            # conflicts by TTC / DRAC (sustained)
            # DRAC is a car-following measure (the follower's braking to match the leader); between
            # vehicles on other courses it mostly measures how far a constant velocity is extrapolated.
            following = pm.angle < cfg.rear_end_max_deg
            # (the rules since: touching pairs raise no conflict, left to the crash detector, nor do pairs
            # whose positions are known worse than contact_max_pos_std_m)
            placed = np.sqrt(np.linalg.eigvalsh(batch.pred_cov[:, 0])[:, -1]) <= cfg.contact_max_pos_std_m
            apart = (pm.gap > cfg.contact_gap_m) & placed[:, None] & placed[None, :]
            hit = (
                gate
                & apart
                & ((pm.ttc <= cfg.ttc_s) | (following & (np.nan_to_num(pm.drac, nan=0.0) >= cfg.drac_mps2)))
            )
            for i, j in zip(*(k.tolist() for k in np.nonzero(np.triu(hit, k=1))), strict=True):
                if pm.angle[i, j] >= cfg.opposite_min_deg and not self._paths_meet(batch, i, j):
                    continue  # oncoming traffic passing in its own lane
                key = ("conflict", *sorted((int(ids[i]), int(ids[j]))))
                if self._timers.update(key, t) >= cfg.conflict_sustain_s:
                    m = self._pair_dict(batch, pm, i, j)
                    self._conflict(out, frame, t, key, m, self._mid(batch, i, j))
            # contacts (crash detection)
            mature = batch.n_obs >= cfg.contact_min_obs
            if batch.pred_cov.shape[1]:
                # Far away (a pixel is metres of road) or coasting, a footprint may touch another by chance.
                mature &= np.sqrt(np.linalg.eigvalsh(batch.pred_cov[:, 0])[:, -1]) <= cfg.contact_max_pos_std_m
            # (after the conflicts: their records may have made some gaps exact)
            # (the rule since: a pair closing at v m/s touches within v * dt / 2 of its gap, between frames)
            reach = np.full((n, n), cfg.contact_gap_m)
            for i in range(n):
                for j in range(n):
                    a = float(pm.closing[i, j])
                    b = float(pm.gap[i, j]) / float(pm.ttc[i, j]) if pm.ttc[i, j] > 0 else 0.0
                    rate = math.nan if math.isnan(a) or math.isnan(b) else max(a, b, 0.0)
                    reach[i, j] += 0.5 * (rate if math.isfinite(rate) else 0.0) * dt
            touch = gate & mature[:, None] & mature[None, :] & (pm.gap <= reach)
            for i, j in zip(*(k.tolist() for k in np.nonzero(np.triu(touch, k=1))), strict=True):
                if pm.angle[i, j] >= cfg.opposite_min_deg and not self._paths_meet(batch, i, j):
                    continue  # oncoming vehicles whose outlines merged in the image as they passed
                pair = tuple(sorted((int(ids[i]), int(ids[j]))))
                if pair not in self._contacts:
                    self._contacts[pair] = self._new_contact(t, batch, pm, i, j)
                c = self._contacts[pair]
                c.last_t = t
                c.max_overlap = max(c.max_overlap, _overlap_fraction(batch.footprint[i], batch.footprint[j]))
        # conflicts by PET (instantaneous: the measure already spans the two passages)
        for ev in measures.pet:
            i, j = index.get(ev.first), index.get(ev.second)
            if i is None or j is None or ev.pet_s > cfg.pet_s or ev.angle_deg < cfg.rear_end_max_deg:
                continue
            if not (valid[i] and valid[j] and max(speed[i], speed[j]) >= cfg.min_conflict_speed_kmh / KMH):
                continue
            if pm.gap[i, j] <= cfg.contact_gap_m or not (placed[i] and placed[j]):
                continue
            key = ("conflict", *sorted((ev.first, ev.second)))
            m = self._pair_dict(batch, pm, i, j)
            m["pet_s"] = ev.pet_s
            m["angle_deg"] = ev.angle_deg
            m["conflict_type_code"] = float(conflict_type(ev.angle_deg, cfg))
            self._conflict(out, frame, t, key, m, ev.location)
        self._crash_detected(out, frame, t, batch, pm, index)
        self._close_following(out, frame, t, batch, pm, valid)
        self._crash_predicted(out, frame, t, batch, pm, measures, index, valid)
        self._stopped(out, frame, t, batch, valid)
        self._speeding(out, frame, t, batch, valid)
        self._expire(t)
        return out

    def _remember(self, t: float, batch: VehicleBatch) -> None:
        w = self.cfg.decel_window_s
        with np.errstate(divide="ignore", invalid="ignore"):
            head = batch.vel / batch.speed[:, None]  # used only where speed > 0.5: vel / speed, all at once
        vel = batch.vel
        for k, (vid, sp, n) in enumerate(
            zip(batch.ids.tolist(), batch.speed.tolist(), batch.n_obs.tolist(), strict=True)
        ):
            mem = self._vehicles.get(vid)
            if mem is None:
                mem = self._vehicles[vid] = _RefVehicle()
            mem.push(t, sp, vel[k], head[k], w)
            if n != mem.n_obs:
                mem.n_obs, mem.last_fix = n, t

    def _close_following(self, out, frame, t, batch: VehicleBatch, pm, valid: np.ndarray) -> None:
        cfg = self.cfg
        lead = pm.leader
        has = np.nonzero(lead >= 0)[0]
        hw_all = pm.headway[has, lead[has]]
        close = has[valid[has] & valid[lead[has]] & (hw_all < cfg.headway_s)]
        for i in close.tolist():
            j = int(lead[i])
            hw = pm.headway[i, j]
            key = ("close_following", int(batch.ids[i]), int(batch.ids[j]))
            if self._timers.update(key, t) < cfg.close_following_sustain_s:
                continue
            sev = 1.0 - hw / cfg.headway_s

            def measures(i: int = i, j: int = j, hw: float = hw) -> dict[str, float | None]:
                # (leader pairs' gaps are exact already: building these later changes nothing in pm)
                return {**self._pair_dict(batch, pm, i, j), "headway_s": float(hw)}

            self._emit(out, key, "close_following", key[1:], frame, t, sev, self._mid(batch, i, j), measures)

    def _expire(self, t: float) -> None:
        cfg = self.cfg
        self._timers.prune(t)
        if len(self._incidents) > 64:
            self._incidents = {k: v for k, v in self._incidents.items() if t - v.last_t <= cfg.incident_close_s}
        if len(self._records) > self.MAX_RECORDS:
            excess = len(self._records) - self.MAX_RECORDS
            for k in sorted(self._records, key=lambda k: self._records[k].t_end)[:excess]:
                del self._records[k]
        old = [k for k, v in self._vehicles.items() if t - v.last_seen > cfg.incident_close_s]
        for k in old:
            del self._vehicles[k]


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------

LANES = np.array([9.3, 12.8, 17.3, 20.8])  # two lanes each way, as bench.pipeline lays them out


def _lanes(rng: np.random.Generator, n: int, t: float = 0.0) -> VehicleBatch:
    """Traffic both ways on four lanes: followers, touching and overlapping pairs, stopped vehicles."""
    lane = rng.integers(0, 4, n)
    sign = np.where(lane < 2, 1.0, -1.0)
    x = rng.uniform(0, 6.0 * max(n, 1), n)
    length, width = rng.uniform(3.8, 6.0, n), rng.uniform(1.6, 2.1, n)
    # some vehicles right behind another one: touching, overlapping (box noise) or a hand apart
    k = n // 3
    if k and n > k:
        src = rng.integers(k, n, k)
        lane[:k] = lane[src]
        sign[:k] = sign[src]
        x[:k] = x[src] - sign[src] * (
            0.5 * (length[src] + length[:k]) + rng.choice([-0.4, 0.0, 0.05, 0.3, 0.9, 2.0], k)
        )
    y = LANES[lane] + rng.normal(0, 0.25, n)
    speed = rng.uniform(5, 30, n)
    speed[rng.random(n) < 0.15] = 0.0  # stopped
    speed[rng.random(n) < 0.05] = 0.3  # creeping: heading from the footprint
    heading = np.where(sign > 0, 0.0, np.pi) + rng.normal(0, 0.03, n)
    heading[rng.random(n) < 0.1] += rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.5)  # changing lanes
    vel = np.stack([np.cos(heading), np.sin(heading)], axis=1) * speed[:, None]
    pos = np.stack([x + vel[:, 0] * t, y + vel[:, 1] * t], axis=1)
    fp = np.array([box_footprint(p, a, b, h) for p, a, b, h in zip(pos, length, width, heading, strict=True)])
    return VehicleBatch.from_kinematics(
        rng.permutation(1000)[:n] + 1, pos, vel, fp.reshape(n, 4, 2), n_obs=rng.integers(1, 40, n)
    )


def _mixed(rng: np.random.Generator, n: int) -> VehicleBatch:
    """Any headings and sizes in a small square (crossings, near pairs), some standing, some corner-wound."""
    pos = rng.uniform(0, 2.5 * max(n, 2), (n, 2))
    pos[: n // 4] = pos[n // 4 : 2 * (n // 4)] + rng.normal(0, 1.5, (n // 4, 2))
    heading = rng.uniform(-np.pi, np.pi, n)
    fp = np.array(
        [box_footprint(p, rng.uniform(3.5, 6), rng.uniform(1.6, 2.2), h) for p, h in zip(pos, heading, strict=True)]
    )
    fp = fp.reshape(n, 4, 2)
    flip = rng.random(n) < 0.3
    fp[flip] = fp[flip][:, ::-1]  # clockwise outlines
    vel = np.stack([np.cos(heading), np.sin(heading)], 1) * rng.uniform(0, 30, (n, 1))
    vel[rng.random(n) < 0.15] = 0.0
    return VehicleBatch.from_kinematics(np.arange(n) * 3 + 5, fp.mean(axis=1), vel, fp, n_obs=rng.integers(1, 40, n))


def _same_pm(a: PairMeasures, b: PairMeasures) -> None:
    for name in ("gap", "ttc", "drac", "closing", "delta_v", "angle", "headway", "leader", "heading"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.gap_exact is None) == (b.gap_exact is None)
    if a.gap_exact is not None:
        np.testing.assert_array_equal(a.gap_exact, b.gap_exact)


CONFIGS = [
    DangerConfig(),
    DangerConfig(contact_gap_m=1.5, follow_lateral_overlap_m=0.0, headway_min_speed_kmh=0.0, ttc_horizon_s=3.0),
]
SIZES = [0, 1, 2, 3, 7, DENSE_GAPS_MAX, DENSE_GAPS_MAX + 1, 30, 64, 100]


@pytest.mark.parametrize("scene", [_lanes, _mixed])
@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("cfg", CONFIGS, ids=["default", "wide"])
def test_pair_measures_are_the_old_ones(scene, n: int, cfg: DangerConfig) -> None:
    for seed in range(6):
        rng = np.random.default_rng(1000 * n + seed)
        b = scene(rng, n)
        old, new = _ref_pair_measures(b, cfg), pair_measures(b, cfg)
        _same_pm(old, new)
        # the exact gaps asked for later (alerts) are those of before too
        for _ in range(min(n * n, 10)):
            i, j = (int(v) for v in rng.integers(0, n, 2))
            assert old.exact_gap(i, j) == new.exact_gap(i, j)
        _same_pm(old, new)
        if n:
            g = pairwise_gaps(b.footprint)
            _same_pm(_ref_pair_measures(b, cfg, g.copy()), pair_measures(b, cfg, g.copy()))


@pytest.mark.parametrize("n", SIZES)
def test_the_helpers_are_the_old_ones(n: int) -> None:
    cfg = DangerConfig()
    for seed in range(6):
        rng = np.random.default_rng(7 + 31 * n + seed)
        b = (_lanes if seed % 2 else _mixed)(rng, n)
        np.testing.assert_array_equal(_ref_headings(b), headings(b))
        head = headings(b)
        for got, want in zip(time_headway(b, head, cfg), _ref_time_headway(b, head, cfg), strict=True):
            np.testing.assert_array_equal(got, want)
        g_old, e_old = _ref_near_gaps(b.footprint)
        g_new, e_new = near_gaps(b.footprint)
        np.testing.assert_array_equal(g_old, g_new)
        np.testing.assert_array_equal(e_old, e_new)
        np.testing.assert_array_equal(
            _ref_swept_ttc(b.footprint, b.vel, g_old, cfg), swept_ttc(b.footprint, b.vel, g_old, cfg)
        )
        for cell in (0.5, 0.3):
            for got, want in zip(raster_cells(b.footprint, cell), _ref_raster_cells(b.footprint, cell), strict=True):
                np.testing.assert_array_equal(got, want)
        if n:
            i, j = rng.integers(0, n, (2, 3 * n))
            np.testing.assert_array_equal(
                pair_gaps(b.footprint[i], b.footprint[j]), _ref_pair_gaps(b.footprint[i], b.footprint[j])
            )


def test_pair_gaps_on_degenerate_and_touching_quads_are_the_old_ones() -> None:
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    point = np.zeros((4, 2)) + [3.0, 0.5]  # all corners in one point: zero-length edges
    line = np.array([[2.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 1.0]])
    q1 = np.stack([sq, sq, sq, sq, point, line, sq + [1.0, 0.0], sq + [0.5, 0.5], sq * 0.2 + 0.4])
    q2 = np.stack([sq, sq + [1.0, 1.0], sq + [2.0, 0.0], point, line, point, sq, sq, sq])
    np.testing.assert_array_equal(pair_gaps(q1, q2), _ref_pair_gaps(q1, q2))
    np.testing.assert_array_equal(pair_gaps(q2, q1), _ref_pair_gaps(q2, q1))
    empty = np.zeros((0, 4, 2))
    np.testing.assert_array_equal(pair_gaps(empty, empty), _ref_pair_gaps(empty, empty))


def _pet_frames(rng: np.random.Generator, n: int, frames: int) -> list[tuple[float, VehicleBatch]]:
    """Two streams crossing at right angles and a lane of followers, some vehicles leaving and coming back."""
    out = []
    ids = np.arange(n) + 1
    kind = np.arange(n) % 3
    start = rng.uniform(-40, 0, n)
    speed = rng.uniform(6, 15, n)
    for f in range(frames):
        t = f * 0.04
        s = start + speed * t
        pos = np.where((kind == 0)[:, None], np.stack([s, np.full(n, 10.0)], 1), np.stack([np.full(n, 5.0), s], 1))
        pos[kind == 2] = np.stack([s, np.full(n, 10.5)], 1)[kind == 2]  # overlapping the first stream's lane
        vel = np.where((kind == 1)[:, None], np.stack([np.zeros(n), speed], 1), np.stack([speed, np.zeros(n)], 1))
        head = np.where(kind == 1, np.pi / 2, 0.0) + rng.normal(0, 0.02, n)
        seen = rng.random(n) > 0.1
        fp = np.stack([box_footprint(p, 4.5, 1.8, h) for p, h in zip(pos, head, strict=True)]).reshape(n, 4, 2)
        b = VehicleBatch.from_kinematics(ids[seen], pos[seen], vel[seen], fp[seen])
        out.append((t, b))
    return out


@pytest.mark.parametrize(
    "cfg", [DangerConfig(), DangerConfig(extent_m=(-10.0, 30.0, 0.0, 25.0), pet_cell_m=0.3)], ids=["grown", "fixed"]
)
@pytest.mark.parametrize("n", [1, 5, 30])
def test_pet_events_and_grid_are_the_old_ones(cfg: DangerConfig, n: int) -> None:
    rng = np.random.default_rng(n)
    old, new = _RefPetTracker(cfg), PetTracker(cfg)
    total = 0
    for t, b in _pet_frames(rng, n, 120):
        head = _ref_headings(b) if rng.random() < 0.5 else None
        ev_old, ev_new = old.update(t, b, head), new.update(t, b, head)
        assert ev_old == ev_new
        assert all(type(e) is PetEvent and type(e.first) is int and type(e.location[0]) is float for e in ev_new)
        total += len(ev_new)
        np.testing.assert_array_equal(old._i0, new._i0)
        np.testing.assert_array_equal(old._t, new._t)
        np.testing.assert_array_equal(old._id, new._id)
        np.testing.assert_array_equal(old._h, new._h)
    assert n < 5 or total > 0  # the scene has encroachments to compare
    assert old.update(9.0, _lanes(rng, 0)) == new.update(9.0, _lanes(rng, 0)) == []


def _measures(frame: int, t: float, b: VehicleBatch, pet: PetTracker, ref: bool) -> FrameMeasures:
    pm = _ref_pair_measures(b, pet.cfg) if ref else pair_measures(b, pet.cfg)
    return FrameMeasures(frame, t, pm, pet.update(t, b, pm.heading), danger_map(b, pet.cfg))


def _same_engines(batches, cfg: DangerConfig) -> int:
    """Both engines, each fed by its own measures, frame by frame; the number of alerts."""
    old, new = _RefEngine(cfg, camera="c"), EventEngine(cfg, camera="c")
    pet_old, pet_new = _RefPetTracker(cfg), PetTracker(cfg)
    count = 0
    for f, (t, b) in enumerate(batches):
        a_old = old.step(f, t, b, _measures(f, t, b, pet_old, True))
        a_new = new.step(f, t, b, _measures(f, t, b, pet_new, False))
        assert [a.model_dump() for a in a_old] == [a.model_dump() for a in a_new]
        assert set(old._vehicles) == set(new._vehicles)
        count += len(a_new)
    assert old.ssam_csv() == new.ssam_csv()
    assert old.hotspots_json() == new.hotspots_json()
    assert sorted(old._incidents) == sorted(new._incidents)
    return count


@pytest.mark.parametrize(
    "scene", [rear_end, near_miss, steady, pile_up, crossing(0.6), crossing(1.5), oncoming_overlap]
)
def test_alerts_of_the_scripted_scenes_are_the_old_ones(scene) -> None:
    batches = [(k * 0.04, scripted_batch(scene(k * 0.04), n_obs=k + 1)) for k in range(200)]
    _same_engines(batches, DangerConfig())


def _busy(rng: np.random.Generator, n: int, frames: int) -> list[tuple[float, VehicleBatch]]:
    """Traffic both ways with close followers, a braking pair that touches, a breakdown and speeders."""
    base = _lanes(rng, n)
    ids, pos, vel, fp0 = base.ids, base.pos.copy(), base.vel.copy(), base.footprint - base.pos[:, None, :]
    out = []
    for f in range(frames):
        t = f * 0.04
        vel[0] *= 0.93 if f > 40 else 1.0  # the first vehicle brakes hard, whoever follows it closes in
        pos = pos + vel * 0.04
        seen = rng.random(n) > 0.03  # a vehicle is missed now and then
        n_obs = np.minimum(f + 1, 30) - (np.arange(n) % 7 == 0) * (f % 9)  # some tracks restart
        b = VehicleBatch.from_kinematics(
            ids[seen], pos[seen], vel[seen], (fp0 + pos[:, None, :])[seen], n_obs=n_obs[seen]
        )
        out.append((t, b))
    return out


@pytest.mark.parametrize("n", [2, 12, 30, 60])
def test_alerts_of_busy_random_traffic_are_the_old_ones(n: int) -> None:
    total = 0
    for seed, cfg in enumerate(
        [
            DangerConfig(),
            DangerConfig(speed_limit_kmh=60.0, min_obs=3, drac_mps2=1.0, grace_s=0.1, incident_close_s=0.5),
        ]
    ):
        total += _same_engines(_busy(np.random.default_rng(100 * n + seed), n, 150), cfg)
    assert n < 12 or total > 0
