"""Surrogate safety measures for all vehicle pairs at once (DESIGN.md step 6).

Time to collision (TTC) under constant velocity between the footprints themselves (the exact
first-contact time of two translating convex quadrangles), time headway, deceleration rate to
avoid the crash (DRAC), post-encroachment time (PET) from a short occupancy history on a road
grid, and the conflict type by the angle between headings (SSAM).  Everything is in the road
frame: metres, seconds; x along the traffic, y across.

Conventions: a measure that does not apply (vehicles not closing, no leader, ...) is ``inf`` in
the (N, N) arrays, never zero; ``None`` when it leaves the process (JSON has no infinity).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from service.danger_config import DangerConfig
from service.gaps import pair_gaps, pairwise_gaps

if TYPE_CHECKING:
    from service.kinematics import RoadKinematics

KMH = 3.6  # km/h per m/s
CONFLICT_TYPES = ("rear_end", "lane_change", "crossing")


@dataclass
class VehicleBatch:
    """The vehicles of one frame, as the kinematics stage hands them on (road frame, SI units).

    ``speed`` is in m/s (``|vel|`` as the filter reports it); ``pred_mean``/``pred_cov`` are the
    predicted centre and its covariance at each of ``horizons`` seconds ahead.
    """

    ids: np.ndarray  # (N,) int
    cls: np.ndarray  # (N,) str
    pos: np.ndarray  # (N, 2) m, footprint centre
    vel: np.ndarray  # (N, 2) m/s
    acc: np.ndarray  # (N, 2) m/s²
    speed: np.ndarray  # (N,) m/s
    footprint: np.ndarray  # (N, 4, 2) m
    pred_mean: np.ndarray  # (N, H, 2) m
    pred_cov: np.ndarray  # (N, H, 2, 2) m²
    horizons: np.ndarray  # (H,) s
    n_obs: np.ndarray  # (N,) int
    # (N, 2) unit direction each vehicle has travelled lately (`RoadKinematics`; zero where it has not moved a
    # metre yet): a standing or creeping vehicle's heading (`headings`).  None: unknown for all (zeros).
    travel: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        n = len(self.ids)
        self.horizons = np.asarray(self.horizons, dtype=np.float64).reshape(-1)
        h = len(self.horizons)
        self.cls = np.asarray(self.cls, dtype=str).reshape(-1) if n else np.zeros(0, dtype=str)
        expect = {
            "pos": (n, 2),
            "vel": (n, 2),
            "acc": (n, 2),
            "speed": (n,),
            "footprint": (n, 4, 2),
            "pred_mean": (n, h, 2),
            "pred_cov": (n, h, 2, 2),
            "n_obs": (n,),
        }
        for name, shape in expect.items():
            arr = np.asarray(getattr(self, name), dtype=np.int64 if name == "n_obs" else np.float64)
            if arr.size == 0 and n == 0:
                arr = arr.reshape(shape)
            if arr.shape != shape:
                raise ValueError(f"VehicleBatch.{name}: expected shape {shape} for {n} vehicles, got {arr.shape}")
            setattr(self, name, arr)
        if self.cls.shape != (n,):
            raise ValueError(f"VehicleBatch.cls: expected shape ({n},), got {self.cls.shape}")
        travel = np.zeros((n, 2)) if self.travel is None else np.asarray(self.travel, dtype=np.float64)
        if travel.size == 0 and n == 0:
            travel = travel.reshape(0, 2)
        if travel.shape != (n, 2) or not np.isfinite(travel).all():
            raise ValueError(f"VehicleBatch.travel: expected finite directions of shape {(n, 2)}, got {travel.shape}")
        self.travel = travel
        self._check_ids_unique()
        _check_batch_horizons(self.horizons)
        self._check_finite(("pos", "vel", "footprint"))

    def _check_ids_unique(self) -> None:
        if len(set(self.ids.tolist())) != len(self.ids):  # (np.unique's sort costs more at these sizes)
            raise ValueError("VehicleBatch.ids: ids must be unique within a frame")

    def _check_finite(self, names: tuple[str, ...]) -> None:
        for name in names:
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"VehicleBatch.{name}: values must be finite")

    @staticmethod
    def _trusted(**arrays: np.ndarray) -> VehicleBatch:
        """A batch of arrays already of the right dtypes and shapes, built without `__post_init__`.

        For callers that made (or checked) them so, and checked the values that could be wrong:
        the checks cost more than the rest of building a frame's batch.
        """
        batch = object.__new__(VehicleBatch)
        batch.__dict__.update(arrays)
        return batch

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, idx: np.ndarray) -> VehicleBatch:
        """The batch of vehicles ``idx`` (indices or a boolean mask), in that order."""
        rows = {name: getattr(self, name)[idx] for name in _ROW_FIELDS}
        if isinstance(idx, np.ndarray) and idx.ndim == 1 and idx.dtype.kind in "biu" and len(self):
            # Rows of a checked batch keep their dtypes, shapes and finite values: only repeated
            # indices can make it invalid (numpy raises on a wrong mask or index itself).
            sub = VehicleBatch._trusted(**rows, horizons=self.horizons)
            if len(sub):  # (an empty batch takes `__post_init__`'s canonical empty arrays)
                if idx.dtype.kind != "b":
                    sub._check_ids_unique()
                return sub
        return VehicleBatch(**rows, horizons=self.horizons)

    @classmethod
    def from_kinematics(
        cls,
        ids: np.ndarray,
        pos: np.ndarray,
        vel: np.ndarray,
        footprint: np.ndarray,
        horizons: np.ndarray = (0.12, 0.24, 0.5, 1.0, 1.5, 2.0),
        sigma0_m: float = 0.1,
        sigma_rate_mps: float = 0.3,
        n_obs: int | np.ndarray = 25,
        classes: np.ndarray | None = None,
        acc: np.ndarray | None = None,
    ) -> VehicleBatch:
        """A batch with exact kinematic predictions and an isotropic sigma ``sigma0 + rate·h``.

        Constant velocity, or constant acceleration when ``acc`` is given (a braking vehicle
        stops rather than reverses).  For tests, benchmarks and replaying ground-truth
        trajectories (the synthetic world).
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = len(ids)
        pos = np.asarray(pos, dtype=np.float64).reshape(n, 2)
        vel = np.asarray(vel, dtype=np.float64).reshape(n, 2)
        a = np.zeros((n, 2)) if acc is None else np.asarray(acc, dtype=np.float64).reshape(n, 2)
        hz = np.asarray(horizons, dtype=np.float64).reshape(-1)
        # Braking (a against v) ends at standstill: t_stop = |v|² / (-a·v).
        av = np.einsum("nk,nk->n", a, vel)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_stop = np.where(av < 0, np.einsum("nk,nk->n", vel, vel) / -av, np.inf)
        h = np.minimum(hz[None, :], t_stop[:, None])[..., None]  # (N, H, 1)
        mean = pos[:, None, :] + vel[:, None, :] * h + 0.5 * a[:, None, :] * h**2
        sig = sigma0_m + sigma_rate_mps * hz
        cov = np.zeros((n, len(hz), 2, 2))
        cov[..., 0, 0] = sig**2
        cov[..., 1, 1] = sig**2
        return cls(
            ids=ids,
            cls=np.array(["car"] * n) if classes is None else np.asarray(classes, dtype=str),
            pos=pos,
            vel=vel,
            acc=a,
            speed=np.linalg.norm(vel, axis=1),
            footprint=footprint,
            pred_mean=mean,
            pred_cov=cov,
            horizons=hz,
            n_obs=np.broadcast_to(np.asarray(n_obs), (n,)).copy(),
        )


# The per-vehicle fields (all but ``horizons``), which `VehicleBatch.take` takes rows of.
_ROW_FIELDS = tuple(f.name for f in fields(VehicleBatch) if f.name != "horizons")


def _check_batch_horizons(h: np.ndarray) -> None:
    """Increasing positive seconds, one number at a time (a few of them: numpy's per-call cost dominates).

    As ``np.diff(h) <= 0`` and ``h <= 0`` would flag them (NaN passes, as it did).
    """
    hl = h.tolist()
    if any(b - a <= 0 for a, b in zip(hl[:-1], hl[1:], strict=True)) or any(v <= 0 for v in hl):
        raise ValueError(f"VehicleBatch.horizons: expected increasing positive seconds, got {h}")


def batch_from_state(
    kin: RoadKinematics,
    ids: np.ndarray | Sequence[int],
    footprint_rel: np.ndarray,
    classes: np.ndarray | Sequence[str],
    horizons: np.ndarray | Sequence[float],
    min_obs: int = 0,
) -> VehicleBatch:
    """The frame's batch of vehicles ``ids`` with at least ``min_obs`` fixes: one state, one prediction call.

    ``footprint_rel`` (N, 4, 2) are the footprints relative to their centres, ``classes`` (N,) the
    class names.  Horizon 0 is predicted along with ``horizons``: a coasting vehicle then stands
    where the filter expects it now, not where it was last seen, and its footprint is placed there.
    """
    ids_a = np.asarray(ids, dtype=np.int64).reshape(-1)
    hz = np.asarray(horizons, dtype=np.float64).reshape(-1)
    n = len(ids_a)
    rel = np.asarray(footprint_rel, dtype=np.float64)
    if rel.size == 0:
        rel = rel.reshape(0, 4, 2)
    if rel.shape != (n, 4, 2):
        raise ValueError(f"batch_from_state: footprint_rel must have shape ({n}, 4, 2) for {n} ids, got {rel.shape}")
    cls = np.asarray(classes, dtype=str).reshape(-1)
    if cls.shape != (n,):
        raise ValueError(f"batch_from_state: classes must name the {n} ids' classes, got {cls.shape[0]} names")
    # The kept vehicles' state and prediction from one id lookup (the numbers of `state` and `predict`).
    motion = kin.frame_motion(ids_a, np.concatenate([[0.0], hz]), min_obs) if n else None
    keep = motion.keep if motion is not None else np.zeros(0, dtype=bool)
    ids_a, rel, cls = ids_a[keep], rel[keep], cls[keep]
    if motion is None or len(ids_a) == 0:
        return VehicleBatch(
            ids=ids_a,
            cls=np.zeros(0, dtype=str),
            pos=np.zeros((0, 2)),
            vel=np.zeros((0, 2)),
            acc=np.zeros((0, 2)),
            speed=np.zeros(0),
            footprint=np.zeros((0, 4, 2)),
            pred_mean=np.zeros((0, len(hz), 2)),
            pred_cov=np.zeros((0, len(hz), 2, 2)),
            horizons=hz,
            n_obs=np.zeros(0, dtype=np.int64),
        )
    vel, mean = motion.vel, motion.mean
    pos = mean[:, 0, :]
    batch = VehicleBatch._trusted(
        ids=ids_a,
        cls=cls,
        pos=pos,
        vel=vel,
        acc=motion.acc,
        speed=motion.speed,
        footprint=rel + pos[:, None, :],
        pred_mean=mean[:, 1:],
        pred_cov=motion.cov[:, 1:],
        horizons=hz,
        # what the safety measures may trust: fixes since the track last jumped onto another blob
        n_obs=motion.n_steady,
        travel=motion.travel,
    )
    # Every array has its dtype and shape by construction: what `__post_init__` would still find
    # wrong is a repeated id, bad horizons or non-finite values (a finite footprint, the centre
    # plus finite offsets, has a finite centre: on any doubt all three are checked in its order).
    batch._check_ids_unique()
    _check_batch_horizons(hz)
    if not (np.isfinite(batch.footprint).all() and np.isfinite(vel).all()):
        batch._check_finite(("pos", "vel", "footprint"))
    return batch


def box_footprint(center: np.ndarray, length: float = 4.5, width: float = 1.8, heading: float = 0.0) -> np.ndarray:
    """(4, 2) rectangle centred at ``center`` with its long axis at ``heading`` radians (counter-clockwise)."""
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * [length / 2, width / 2]
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(center, dtype=np.float64) + local @ rot.T


@dataclass
class PairMeasures:
    """All-pairs measures of one frame; (N, N) arrays are symmetric except headway (row = follower)."""

    gap: np.ndarray  # (N, N) m
    ttc: np.ndarray  # (N, N) s, inf where not on a collision course within ttc_horizon_s
    drac: np.ndarray  # (N, N) m/s², nan where TTC is undefined or zero (already in contact)
    closing: np.ndarray  # (N, N) m/s, rate at which the centres approach (negative: separating)
    delta_v: np.ndarray  # (N, N) m/s, |v_i - v_j|
    angle: np.ndarray  # (N, N) degrees between headings, 0..180
    headway: np.ndarray  # (N, N) s, row follower to column leader; inf elsewhere
    leader: np.ndarray  # (N,) index of each vehicle's leader, -1 for none
    heading: np.ndarray  # (N, 2) unit heading used (velocity direction, footprint axis when slow)
    # Where False, ``gap`` is only a lower bound (the distance between the footprints' bounding boxes,
    # beyond NEAR_GAP_M): every threshold applied to gaps is far below it.  None: all exact.
    gap_exact: np.ndarray | None = None  # (N, N) bool
    footprint: np.ndarray | None = None  # (N, 4, 2) m, for `exact_gap`

    @functools.cached_property
    def width(self) -> np.ndarray:
        """(N,) m: each footprint's extent across its heading (``heading``: a standing vehicle's is the way it
        came, not its velocity's noise).  A road vehicle is at most 2.6 m wide; a wider footprint is a blob of
        several or a box fitted to part of one."""
        if self.footprint is None:
            raise ValueError("PairMeasures.width needs the footprints the measures were taken on")
        across = np.stack([-self.heading[:, 1], self.heading[:, 0]], axis=1)
        proj = np.einsum("nkd,nd->nk", self.footprint, across)
        return proj.max(axis=1) - proj.min(axis=1)

    def exact_gap(self, i: int, j: int) -> float:
        """The exact footprint gap of pair (i, j), computed on demand where ``gap`` holds a bound."""
        if self.gap_exact is None or self.gap_exact[i, j] or self.footprint is None:
            return float(self.gap[i, j])
        _set_exact_gaps(self.gap, self.gap_exact, self.footprint, np.array([i]), np.array([j]))  # asked once, kept
        return float(self.gap[i, j])


def headings(batch: VehicleBatch, min_speed_mps: float = 0.5, travel_below_mps: float = 2.0) -> np.ndarray:
    """Unit heading per vehicle: the velocity direction; below ``travel_below_mps`` the way it last travelled
    (`travel`) where known; else below ``min_speed_mps`` the footprint's long axis (towards +x).

    A standing or creeping vehicle's velocity is mostly noise (a bus at its stop, estimated at 3-5 km/h, read
    as heading 60-70 degrees off the road).  Its footprint's axis has no front: towards +x, a car standing in a
    lane of traffic coming towards -x faced the car that ran up behind it, and their conflict read as head-on
    (and a passage over the cells it had left, as crossing) on cameras that see that lane coming.
    """
    n = len(batch)
    if n == 0:
        return np.zeros((0, 2))
    fp, vel = batch.footprint, batch.vel
    # Norms as the root of the two squares: the sum np.linalg.norm computes, without its per-call
    # cost (most of the time on a few vehicles).  Roots, not squares, are compared: distinct
    # squares may share a root, and ties must go as before.
    e1, e2 = fp[:, 1] - fp[:, 0], fp[:, 2] - fp[:, 1]
    long_axis = np.where((np.sqrt(_sq2(e1)) >= np.sqrt(_sq2(e2)))[:, None], e1, e2)
    long_axis = np.where(long_axis[:, :1] < 0, -long_axis, long_axis)
    speed = np.sqrt(_sq2(vel))
    d = np.where((speed >= min_speed_mps)[:, None], vel, long_axis)
    travel = batch.travel
    d = np.where(((_sq2(travel) > 0) & (speed < travel_below_mps))[:, None], travel, d)
    norm = np.sqrt(_sq2(d))[:, None]
    return d / np.where(norm > 0, norm, 1.0)


def _sq2(v: np.ndarray) -> np.ndarray:
    """Squared length of each row of (N, 2) vectors."""
    x, y = v[:, 0], v[:, 1]
    return x * x + y * y


_UPPER: dict[int, np.ndarray] = {}


def upper_triangle(n: int) -> np.ndarray:
    """Read-only (n, n) mask of the pairs i < j: ``x & upper_triangle(n)`` is ``np.triu(x, k=1)``, much cheaper."""
    m = _UPPER.get(n)
    if m is None:
        m = np.triu(np.ones((n, n), dtype=bool), k=1)
        m.flags.writeable = False
        if n <= 512:  # (the sizes of a camera's frames: a few masks, kept)
            _UPPER[n] = m
    return m


def angle_between(h1: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """Angle in degrees (0..180) between unit headings, broadcast."""
    dot = np.clip(np.sum(h1 * h2, axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(dot))


def conflict_type(angle_deg: np.ndarray | float, cfg: DangerConfig | None = None) -> np.ndarray:
    """SSAM conflict type index into CONFLICT_TYPES: rear-end < 30°, crossing > 85°, lane change between."""
    cfg = cfg or DangerConfig()
    a = np.asarray(angle_deg, dtype=np.float64)
    return np.where(a < cfg.rear_end_max_deg, 0, np.where(a > cfg.crossing_min_deg, 2, 1))


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _ray_hits(verts: np.ndarray, w: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Earliest t >= 0 at which points ``verts + t·w`` (P, 4, 2) cross an edge of ``poly`` (P, 4, 2); inf if never."""
    return _ray_hits_xy(verts, w[:, 0:1], w[:, 1:2], poly)


def _ray_hits_xy(verts: np.ndarray, wx: np.ndarray, wy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """`_ray_hits` with the motions' components apart, (P, 1) each (no (P, 2) array to build)."""
    # On x and y components apart ([P, vertex, edge] where both appear): the same products as the
    # 2-vectors' cross products, without slicing 4-D arrays.
    ax, ay = poly[:, :, 0], poly[:, :, 1]  # edge starts (P, 4)
    ex, ey = ax[:, _NEXT4] - ax, ay[:, _NEXT4] - ay  # edge vectors
    denom = (wx * ey - wy * ex)[:, None, :]  # (P, 1, 4 edges)
    apx = ax[:, None, :] - verts[:, :, 0, None]  # (P, 4 verts, 4 edges)
    apy = ay[:, None, :] - verts[:, :, 1, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (apx * ey[:, None, :] - apy * ex[:, None, :]) / denom
        s = (apx * wy[:, :, None] - apy * wx[:, :, None]) / denom
    ok = (np.abs(denom) > 1e-12) & (t >= 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
    return np.where(ok, t, np.inf).min(axis=(1, 2))


_NEXT4 = [1, 2, 3, 0]  # each corner's successor: edge k runs from corner k to _NEXT4[k]
_LEFT = np.array([-1.0, 1.0])  # (y, x) * _LEFT: a heading turned a quarter to the left


def swept_ttc(footprints: np.ndarray, vel: np.ndarray, gap: np.ndarray, cfg: DangerConfig | None = None) -> np.ndarray:
    """Exact constant-velocity time to first contact between translating footprints, all pairs (N, N).

    Two translating convex quadrangles first touch where a vertex of one meets an edge of the
    other, so the TTC is the earliest of the 32 vertex-ray/edge crossings (relative motion).
    Pairs already in contact get 0 when their centres approach and inf otherwise; pairs that do
    not close, or would meet only after ``ttc_horizon_s``, get inf.
    """
    fp = np.asarray(footprints, dtype=np.float64)
    return _swept_ttc(fp, np.asarray(vel, dtype=np.float64), np.asarray(gap, dtype=np.float64), cfg or DangerConfig())


def _swept_ttc(fp: np.ndarray, v: np.ndarray, g: np.ndarray, cfg: DangerConfig) -> np.ndarray:
    n = len(fp)
    out = np.full((n, n), np.inf)
    if n < 2:
        return out
    # The pre-tests on dense (N, N) tables, [i, j] for j relative to i (the same numbers as on the
    # list of pairs i < j, cheaper to build than gathered); only the upper triangle is used.
    vx, vy = v[:, 0], v[:, 1]
    wx, wy = vx[None, :] - vx[:, None], vy[None, :] - vy[:, None]  # motion of j relative to i
    wn = np.sqrt(wx * wx + wy * wy)
    # Only pairs that could meet within the horizon need the 32 ray tests: closing fast enough, and
    # the relative path sweeping one footprint over the other.  Across the relative motion nothing
    # changes, so the footprints' extents projected on its normal must overlap (a separating axis).
    ctr = _centres(fp)
    rel = fp - ctr[:, None, :]  # corners about the centre
    rx, ry = rel[:, :, 0], rel[:, :, 1]
    rad = np.sqrt((rx * rx + ry * ry).max(axis=1))
    cx, cy = ctr[:, 0], ctr[:, 1]
    dx, dy = cx[None, :] - cx[:, None], cy[None, :] - cy[:, None]
    upper = upper_triangle(n)
    quick = (wn > cfg.min_closing_mps) & (g <= wn * cfg.ttc_horizon_s) & (g > 0) & upper
    quick &= (dx * wx + dy * wy < 0) | (dx * dx + dy * dy <= (rad[:, None] + rad[None, :]) ** 2)
    qi, qj = np.nonzero(quick)
    if len(qi):
        qw, qwx, qwy = wn[qi, qj], wx[qi, qj], wy[qi, qj]
        nx, ny = (-qwy / qw)[:, None], (qwx / qw)[:, None]
        ext_i = np.abs(rx[qi] * nx + ry[qi] * ny).max(axis=1)
        ext_j = np.abs(rx[qj] * nx + ry[qj] * ny).max(axis=1)
        cand = np.abs(dx[qi, qj] * nx[:, 0] + dy[qi, qj] * ny[:, 0]) <= ext_i + ext_j + 1e-9
        ci, cj = qi[cand], qj[cand]
        if len(ci):
            cwx, cwy = qwx[cand, None], qwy[cand, None]
            # j's corners against i's edges, then i's against j's: one batch, rows independent.
            a, b = np.concatenate([cj, ci]), np.concatenate([ci, cj])
            t12 = _ray_hits_xy(fp[a], np.concatenate([cwx, -cwx]), np.concatenate([cwy, -cwy]), fp[b])
            tt = np.minimum(t12[: len(ci)], t12[len(ci) :])
            out[ci, cj] = out[cj, ci] = np.where(tt <= cfg.ttc_horizon_s, tt, np.inf)
    # In contact already: collision course only if the centres still approach.
    ti, tj = np.nonzero((g <= 0) & upper)
    if len(ti):
        px, py, qx, qy = dx[ti, tj], dy[ti, tj], wx[ti, tj], wy[ti, tj]
        approach = px * qx + py * qy < -cfg.min_closing_mps * np.sqrt(px * px + py * py)
        out[ti, tj] = out[tj, ti] = np.where(approach, 0.0, np.inf)
    return out


def _centres(fp: np.ndarray) -> np.ndarray:
    # The corners' sum in their order, then / 4 (a power of two, so * 0.25 is the same): mean's
    # numbers without its overhead.
    return (fp[:, 0] + fp[:, 1] + fp[:, 2] + fp[:, 3]) * 0.25


def time_headway(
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
    nrm = d[:, ::-1] * _LEFT  # (-d_y, d_x), in one operation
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


def _set_exact_gaps(gap: np.ndarray, exact: np.ndarray, fp: np.ndarray, i: np.ndarray, j: np.ndarray) -> None:
    """Write the exact gaps of pairs (i[k], j[k]) into the symmetric ``gap`` table and mark them exact."""
    if len(i):
        g = pair_gaps(fp[i], fp[j])
        gap[i, j] = gap[j, i] = g
        exact[i, j] = exact[j, i] = True


NEAR_GAP_M = 1.0  # pairs whose bounding boxes are closer get their exact gap in PairMeasures.gap
DENSE_GAPS_MAX = 20  # up to this many vehicles every gap is computed exactly (cheaper than picking pairs)


def near_gaps(footprints: np.ndarray, near_m: float = NEAR_GAP_M) -> tuple[np.ndarray, np.ndarray]:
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
    i, j = np.nonzero(exact & upper_triangle(n))
    _set_exact_gaps(gap, exact, fp, i, j)
    np.fill_diagonal(gap, 0.0)
    return gap, exact


def pair_measures(batch: VehicleBatch, cfg: DangerConfig | None = None, gaps: np.ndarray | None = None) -> PairMeasures:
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
        gap, exact = near_gaps(batch.footprint, max(NEAR_GAP_M, cfg.contact_gap_m))
    else:
        gap = np.asarray(gaps, dtype=np.float64)
    if gap.shape != (n, n):
        raise ValueError(f"gaps: expected shape ({n}, {n}), got {gap.shape}")
    # TTC needs the gap only to skip pairs that cannot meet within its horizon or touch already: a
    # lower bound skips fewer, and the exact contact time of those is beyond the horizon anyway.
    ttc = swept_ttc(batch.footprint, batch.vel, gap, cfg)
    px, py, vx, vy = batch.pos[:, 0], batch.pos[:, 1], batch.vel[:, 0], batch.vel[:, 1]
    dpx, dpy = px[None, :] - px[:, None], py[None, :] - py[:, None]  # [i, j] = j - i
    dvx, dvy = vx[None, :] - vx[:, None], vy[None, :] - vy[:, None]
    dist = np.sqrt(dpx**2 + dpy**2)
    with np.errstate(divide="ignore", invalid="ignore"):
        closing = np.where(dist > 0, -(dpx * dvx + dpy * dvy) / dist, 0.0)
    head = headings(batch)
    # (np.minimum/np.maximum: np.clip's numbers, without its wrapper's cost)
    angle = np.degrees(np.arccos(np.minimum(np.maximum(head @ head.T, -1.0), 1.0)))
    hw, leader = time_headway(batch, head, cfg)
    finite = np.isfinite(ttc)
    if exact is not None:
        # DRAC and the conflict records need the pairs on a collision course exactly, and close
        # following reports each vehicle's gap to its leader every frame: both sets in one batch.
        ci, cj = np.nonzero(finite & ~exact & upper_triangle(n))
        f = np.nonzero(leader >= 0)[0]
        if len(f):
            f = f[~(exact[f, leader[f]] | finite[f, leader[f]])]  # not exact yet, nor in the first set
        if len(f):
            ci, cj = np.concatenate([ci, f]), np.concatenate([cj, leader[f]])
        _set_exact_gaps(gap, exact, batch.footprint, ci, cj)
    with np.errstate(divide="ignore", invalid="ignore"):
        # DRAC = v_c² / (2 gap) with v_c = gap / TTC the mean closing speed until contact.
        drac = np.where(finite & (ttc > 0), gap / (2.0 * ttc**2), np.nan)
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


# --------------------------------------------------------------------------------------------
# Post-encroachment time
# --------------------------------------------------------------------------------------------


@dataclass
class PetEvent:
    """Vehicle ``second`` entered road cells that ``first`` had left ``pet_s`` seconds before."""

    first: int  # vehicle id
    second: int  # vehicle id
    pet_s: float
    angle_deg: float  # between the first's heading when it was there and the second's now
    location: tuple[float, float]


def raster_cells(footprints: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    inside = inside_convex(fp, cx, cy)
    owner, a, b = np.nonzero(inside)
    return owner, gx[owner, a], gy[owner, b]


def inside_convex(fp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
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


class PetTracker:
    """Remembers, per road cell, who last occupied it, when, and heading which way.

    Each frame the footprints are rasterised; a vehicle entering cells last occupied by another
    within ``pet_window_s`` yields a PET (its arrival time minus the other's last presence), the
    minimum over the cells per pair and frame.  The grid is dense and grows with the vehicles
    (or is fixed to ``extent_m``), so the road extent need not be known in advance.
    """

    MAX_CELLS = 4_000_000  # bounds memory (about 100 MB) whatever the tracks do
    MARGIN = 40  # cells added around the vehicles when the grid grows

    def __init__(self, cfg: DangerConfig | None = None) -> None:
        self.cfg = cfg or DangerConfig()
        self._i0 = np.zeros(2, dtype=np.int64)  # lattice index of cell [0, 0] (ix, iy)
        self._t = np.full((0, 0), -np.inf)  # [iy, ix] last time occupied
        self._id = np.full((0, 0), -1, dtype=np.int64)
        self._h = np.zeros((0, 0, 2), dtype=np.float32)
        self._fixed = False
        if self.cfg.extent_m is not None:
            x0, x1, y0, y1 = self.cfg.extent_m
            c = self.cfg.pet_cell_m
            lo = np.floor(np.array([x0, y0]) / c).astype(np.int64)
            hi = np.ceil(np.array([x1, y1]) / c).astype(np.int64)
            self._alloc(lo, hi)
            self._fixed = True

    def _alloc(self, lo: np.ndarray, hi: np.ndarray) -> None:
        shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
        t = np.full(shape, -np.inf)
        vid = np.full(shape, -1, dtype=np.int64)
        h = np.zeros((*shape, 2), dtype=np.float32)
        if self._t.size:
            oy, ox = self._i0[1] - lo[1], self._i0[0] - lo[0]
            sy, sx = self._t.shape
            t[oy : oy + sy, ox : ox + sx] = self._t
            vid[oy : oy + sy, ox : ox + sx] = self._id
            h[oy : oy + sy, ox : ox + sx] = self._h
        self._i0, self._t, self._id, self._h = lo.copy(), t, vid, h

    def _ensure(self, lo: np.ndarray, hi: np.ndarray) -> None:
        if self._fixed:
            return
        cur_lo = self._i0
        cur_hi = self._i0 + np.array(self._t.shape[::-1]) - 1
        if self._t.size and _covers(cur_lo, cur_hi, lo, hi):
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
        head = headings(batch) if heading is None else heading
        owner, ix, iy = raster_cells(batch.footprint, cfg.pet_cell_m)
        if len(owner) == 0:
            return []
        self._ensure(np.array([ix.min(), iy.min()]), np.array([ix.max(), iy.max()]))
        rows, cols = self._t.shape
        c = ix - self._i0[0]
        r = iy - self._i0[1]
        if self._fixed:  # (a grown grid covers every cell of the frame: `_ensure` made it so)
            keep = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            owner, r, c = owner[keep], r[keep], c[keep]
        # Flat cell indices into the grids' flat views: one index for the six reads and writes
        # instead of the (row, column) pair worked out again by each.
        cell = r * cols + c
        t_flat, id_flat, h_flat = self._t.reshape(-1), self._id.reshape(-1), self._h.reshape(-1, 2)
        vid = batch.ids[owner]
        # Read every cell's previous occupant before writing this frame's (simultaneous occupancy is
        # contact, which the gaps report; it is not an encroachment).
        prev_id = id_flat[cell]
        dt = t - t_flat[cell]
        ok = (prev_id >= 0) & (prev_id != vid) & (dt > 0) & (dt <= cfg.pet_window_s)
        hit = np.nonzero(ok)[0]
        ph = h_flat[cell[hit]]  # the headings only where they are needed, still before the writes
        t_flat[cell] = t
        id_flat[cell] = vid
        h_flat[cell] = head[owner].astype(np.float32)  # cast first: a casting scatter is the slow one
        if len(hit) == 0:
            return []
        pid, sid, dt, o = prev_id[hit], vid[hit], dt[hit], owner[hit]
        rr, cc = r[hit], c[hit]
        order = np.lexsort((dt, sid, pid))  # by pair, then shortest PET first
        pid, sid = pid[order], sid[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = (pid[1:] != pid[:-1]) | (sid[1:] != sid[:-1])
        sel = order[first]
        ang = angle_between(ph[sel].astype(np.float64), head[o[sel]])
        x = (cc[sel] + self._i0[0] + 0.5) * cfg.pet_cell_m
        y = (rr[sel] + self._i0[1] + 0.5) * cfg.pet_cell_m
        # Python numbers first (tolist): the same values as int()/float() of each numpy scalar, cheaper.
        return [
            PetEvent(a, b, p, g, (xx, yy))
            for a, b, p, g, xx, yy in zip(
                pid[first].tolist(),
                sid[first].tolist(),
                dt[sel].tolist(),
                ang.tolist(),
                x.tolist(),
                y.tolist(),
                strict=True,
            )
        ]


def _covers(cur_lo: np.ndarray, cur_hi: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether the cell range [cur_lo, cur_hi] (ix, iy) holds [lo, hi]: on Python ints (2 numbers each)."""
    (a, b), (c, d), (e, f), (g, h) = cur_lo.tolist(), cur_hi.tolist(), lo.tolist(), hi.tolist()
    return a <= e and b <= f and g <= c and h <= d
