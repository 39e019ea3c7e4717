"""The BrnoCompSpeed evaluation (``code/eval.py`` of JakubSochor/BrnoCompSpeed), in Python 3.

Written from the dataset's own definitions so that a system is scored exactly as every
paper on BrnoCompSpeed scores it.  Each track is a ragged run of points; all steps work on
the flat concatenation of every track at once (numpy, no per-point Python loops).

Definitions (the original's, in its order):

* Pre-filter: drop cars first seen at or after the last ground-truth crossing (first frame
  / fps >= max over GT cars of the last-listed crossing time); cars whose ``posX`` is a
  number; then drop the points within ``border`` (10) px of the 1920x1080 frame (strictly
  inside is kept); then cars with 5 or fewer points; cars with any point outside the lane
  lines; cars with any point in an invalid lane; cars with fewer than 6 points between the
  first and last measurement lines.
* Crossing of a measurement line: the 6 track points nearest to the line (stable order on
  ties); a least-squares image line ``y = s x + b`` through them; its intersection with
  the measurement line is the spatial crossing.  The crossing time comes from a second
  fit, frame number against the distance along that line from its point at ``y = 0``.
  The start is the last measurement line, the end line 0.  A car whose crossings are not
  finite or fall outside every lane counts as a false positive ("error").
* ``full`` speed: road distance between the two crossings / their time difference.
  ``median`` speed (the default): median over ``i`` of the road distance between points
  ``i`` and ``i + 5`` (all filtered points of the track) / their time difference.
  Road distances use the plane ``n·X + 10 = 0`` and the file's ``scale``.
* Matching: each GT car takes, among the system cars in one of its lanes (the lane of the
  end crossing), the one whose end-crossing time is nearest (first in file order on
  ties), if nearer than 0.2 s.  A system car may match several GT cars (as in the
  original).
* Recall: matched valid GT cars / valid GT cars.  False positives: system cars whose end
  crossing is within [first, last) GT crossing time and that matched no GT car, plus the
  cars whose crossings failed.
* Speed errors over matched valid cars: absolute km/h and relative %, with mean, median,
  95th percentile and worst.
* Calibration errors: every ``distanceMeasurement`` with ``scale`` (m and %); only those
  towards vp1 (with the mean of the scale that would have been right); and the "pure"
  errors, scale-free, from the ratio of every pair of measured distances.

``reported`` mode is crashcast's addition: it scores the ``speed_kmh`` the system wrote
(one number per car, or for per-frame values the one at the car's last filtered point
between the measurement lines) after the same filtering and matching.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from service.brno.data import GroundTruth, SystemResult
from service.calibration import PLANE_OFFSET, Calibration

MODES = ("median", "full", "reported")


@dataclass(frozen=True)
class EvalConfig:
    """The constants of ``code/eval.py``."""

    width: int = 1920
    height: int = 1080
    border: float = 10.0  # SAFE_BORDER_OFFSET
    max_time_diff: float = 0.2  # MAX_TIME_DIFF, seconds
    around: int = 6  # points used to fit a crossing
    point_offset: int = 5  # median mode: speed between points i and i + 5
    min_points: int = 6  # a car needs more than 5 points
    min_between_lines: int = 6
    percentile: float = 95.0


# ----------------------------------------------------------------------------- geometry


def brno_plane_points(cal: Calibration, points: np.ndarray) -> np.ndarray:
    """Camera-centred points (N,3) where the rays meet BrnoCompSpeed's plane ``n·X + 10 = 0``.

    This is ``getWorldCoordinagesOnRoadPlane`` of ``code/loading.py``: unlike
    ``service.geometry`` it keeps points behind the camera (negative ray parameter), so
    tracks that stray above the horizon are measured the way the original measures them.
    Distances between its points times ``scale`` are metres.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    g = np.empty((len(pts), 3))
    g[:, :2] = pts - cal.pp
    g[:, 2] = cal.focal
    # Brno's normal is the unit image direction of vp3 with positive z, i.e. cal.normal.
    offset = float(np.dot(cal.normal[:2], cal.pp)) + PLANE_OFFSET
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -offset / (g @ cal.normal)
    return g * t[:, None]


def lane_of_points(points: np.ndarray, lane_lines: np.ndarray) -> np.ndarray:
    """Lane index (N,) of image points (N,2): the first pair of consecutive lane lines the
    point lies between (on a line counts), or -1 for none (``getLaneForPoint``)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    side = p @ lane_lines[:, :2].T + lane_lines[:, 2]  # (N, L)
    facing = np.einsum("ij,ij->i", lane_lines[:-1, :2], lane_lines[1:, :2])  # (L-1,)
    between = side[:, :-1] * side[:, 1:] * facing <= 0  # NaN compares False
    lane = np.argmax(between, axis=1)
    return np.where(between.any(axis=1), lane, -1)


def between_lines(points: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """``isPointBetweenLines``: (N,) bool, on a line counts as between."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return (p @ l1[:2] + l1[2]) * (p @ l2[:2] + l2[2]) * float(np.dot(l1[:2], l2[:2])) <= 0


# ----------------------------------------------------------------------------- ragged tracks


@dataclass
class _Ragged:
    """Every track's points, concatenated; ``owner`` is the track index of each point."""

    x: np.ndarray
    y: np.ndarray
    f: np.ndarray
    owner: np.ndarray
    n_tracks: int
    k: np.ndarray  # each point's index in its car's original lists (for per-frame speed_kmh)

    @property
    def xy(self) -> np.ndarray:
        return np.column_stack([self.x, self.y])

    def counts(self) -> np.ndarray:
        return np.bincount(self.owner, minlength=self.n_tracks)

    def starts(self) -> np.ndarray:
        c = self.counts()
        return np.concatenate([[0], np.cumsum(c)[:-1]])

    def select_points(self, keep: np.ndarray) -> _Ragged:
        return _Ragged(self.x[keep], self.y[keep], self.f[keep], self.owner[keep], self.n_tracks, self.k[keep])

    def select_tracks(self, keep_tracks: np.ndarray) -> _Ragged:
        """Keep whole tracks (bool (n_tracks,)) and renumber them 0..k-1 in order."""
        new_index = np.cumsum(keep_tracks) - 1
        pk = keep_tracks[self.owner]
        return _Ragged(
            self.x[pk], self.y[pk], self.f[pk], new_index[self.owner[pk]], int(keep_tracks.sum()), self.k[pk]
        )

    def count_true(self, flags: np.ndarray) -> np.ndarray:
        return np.bincount(self.owner, weights=flags.astype(np.float64), minlength=self.n_tracks).astype(int)


def _group_linregress(g: np.ndarray, x: np.ndarray, y: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slope and intercept of y on x per group (``scipy.stats.linregress``);
    NaN/inf where x does not vary, as the Python-2 scipy gave."""
    cnt = np.bincount(g, minlength=n).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        mx = np.bincount(g, x, n) / cnt
        my = np.bincount(g, y, n) / cnt
        dx = x - mx[g]
        sxx = np.bincount(g, dx * dx, n)
        sxy = np.bincount(g, dx * (y - my[g]), n)
        slope = sxy / sxx
        return slope, my - slope * mx


def _crossings(tr: _Ragged, line: np.ndarray, around: int) -> tuple[np.ndarray, np.ndarray]:
    """Spatial (T,2) and temporal (T,) crossing of every track with one measurement line
    (``getCarTimeAndSpatialIntersection``); frames, not seconds."""
    n = tr.n_tracks
    dist = np.abs(tr.x * line[0] + tr.y * line[1] + line[2]) / math.hypot(line[0], line[1])
    idx = np.arange(len(dist))
    order = np.lexsort((idx, dist, tr.owner))  # by track, then distance, stable on ties
    g = tr.owner[order]
    rank = np.arange(len(order)) - tr.starts()[g]
    sel = order[rank < around]
    g, x, y, fr = tr.owner[sel], tr.x[sel], tr.y[sel], tr.f[sel]
    s, b = _group_linregress(g, x, y, n)  # fitted track line  s*x - y + b = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        # Intersection with the measurement line (a, b', c): cross([s, -1, b], line).
        hx = -1.0 * line[2] - b * line[1]
        hy = b * line[0] - s * line[2]
        hw = s * line[1] + line[0]
        ix, iy = hx / hw, hy / hw
        # Reference point of the temporal fit: the track line at image row y = 0.
        nx = -b / s
        # Feet of the perpendiculars from the points onto the track line.
        r = (s[g] * x - y + b[g]) / (s[g] ** 2 + 1.0)
        px, py = x - r * s[g], y + r
        along = np.hypot(px - nx[g], py)
        ts, tb = _group_linregress(g, along, fr, n)
        t = ts * np.hypot(ix - nx, iy) + tb
    return np.column_stack([ix, iy]), t


def _group_median(g: np.ndarray, v: np.ndarray, n: int) -> np.ndarray:
    """``np.median`` per group (NaN for empty groups or groups holding a NaN)."""
    out = np.full(n, np.nan)
    if len(v) == 0:
        return out
    has_nan = np.bincount(g, np.isnan(v).astype(np.float64), n) > 0
    order = np.lexsort((v, g))
    gs, vs = g[order], v[order]
    cnt = np.bincount(gs, minlength=n)
    start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    ok = cnt > 0
    lo = start[ok] + (cnt[ok] - 1) // 2
    hi = start[ok] + cnt[ok] // 2
    with np.errstate(invalid="ignore"):
        out[ok] = 0.5 * (vs[lo] + vs[hi])
    out[has_nan] = np.nan
    return out


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ErrorStats:
    n: int
    mean: float
    median: float
    p95: float
    worst: float

    @classmethod
    def of(cls, errors: np.ndarray, percentile: float = 95.0) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        if e.size == 0:
            return cls(0, math.nan, math.nan, math.nan, math.nan)
        return cls(
            int(e.size),
            float(np.mean(e)),
            float(np.median(e)),
            float(np.percentile(e, percentile)),
            float(np.max(e)),
        )


@dataclass(frozen=True)
class MeasuredCar:
    """A system car that survived the filters and whose crossings could be fitted."""

    car_id: int
    lane: int
    time_first: float  # s, crossing of the last measurement line
    time_last: float  # s, crossing of line 0 (what is matched)
    speed_full: float
    speed_median: float
    speed_reported: float


@dataclass(frozen=True)
class Match:
    gt_id: int
    valid: bool
    gt_speed: float
    matched: bool
    car_id: int | None = None
    speed: float | None = None
    time_diff: float | None = None


@dataclass
class BrnoEvaluation:
    mode: str
    n_gt: int
    n_gt_valid: int
    n_system: int
    filtered_out: dict[str, int]  # why system cars were dropped before scoring
    n_scored: int  # cars that reached the crossing fits
    n_crossing_errors: int  # of those, cars whose crossings failed
    recall: float
    false_positives: int
    speed_abs: ErrorStats  # km/h
    speed_rel: ErrorStats  # %
    distance_abs: ErrorStats  # m, all distanceMeasurement with scale
    distance_rel: ErrorStats
    distance_vp1_abs: ErrorStats  # m, only towards vp1
    distance_vp1_rel: ErrorStats
    pure_calib_abs: ErrorStats  # ratio differences (unit-free)
    pure_calib_rel: ErrorStats  # %
    correct_scale_vp1: float  # mean scale that would make the toVP1 distances right
    used_scale: float
    matches: list[Match] = field(default_factory=list)
    measured: list[MeasuredCar] = field(default_factory=list)

    def to_dict(self, details: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not details:
            d.pop("matches")
            d.pop("measured")
        return _clean(d)

    def table(self) -> str:
        """A readable summary (markdown tables)."""

        def row(name: str, s: ErrorStats, unit: str) -> str:
            return f"| {name} | {s.n} | {s.mean:.2f} | {s.median:.2f} | {s.p95:.2f} | {s.worst:.2f} | {unit} |"

        head = "| measure | n | mean | median | 95 % | worst | unit |\n|---|---|---|---|---|---|---|"
        lines = [
            f"mode: {self.mode}    GT cars: {self.n_gt} ({self.n_gt_valid} valid)    "
            f"system cars: {self.n_system} -> {self.n_scored} after filters, "
            f"{self.n_crossing_errors} crossing failures",
            f"recall: {self.recall:.3f}    false positives: {self.false_positives}    "
            f"filtered out: " + ", ".join(f"{k} {v}" for k, v in self.filtered_out.items()),
            "",
            head,
            row("speed, absolute", self.speed_abs, "km/h"),
            row("speed, relative", self.speed_rel, "%"),
            row("distance (all, with scale)", self.distance_abs, "m"),
            row("distance (all, with scale)", self.distance_rel, "%"),
            row("distance towards vp1", self.distance_vp1_abs, "m"),
            row("distance towards vp1", self.distance_vp1_rel, "%"),
            row("pure calibration (ratios)", self.pure_calib_abs, "-"),
            row("pure calibration (ratios)", self.pure_calib_rel, "%"),
            "",
            f"scale used {self.used_scale:.6g}; scale that fits the vp1 distances {self.correct_scale_vp1:.6g}",
        ]
        return "\n".join(lines)


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN/inf become None, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ----------------------------------------------------------------------------- evaluation


def calibration_errors(gt: GroundTruth, cal: Calibration, percentile: float = 95.0) -> dict[str, Any]:
    """BrnoCompSpeed's calibration error measures for one calibration and recording."""
    pairs = gt.distance_pairs
    truth = gt.distance_m
    to_vp1 = gt.to_vp1
    if len(pairs) == 0:
        empty = ErrorStats.of(np.empty(0))
        return dict.fromkeys(("abs", "rel", "vp1_abs", "vp1_rel", "pure_abs", "pure_rel"), empty) | {
            "correct_scale_vp1": math.nan
        }
    a = brno_plane_points(cal, pairs[:, 0:2])
    b = brno_plane_points(cal, pairs[:, 2:4])
    units = np.linalg.norm(a - b, axis=1)
    measured = cal.metres_per_unit * units
    abs_err = np.abs(measured - truth)
    rel_err = abs_err / truth * 100.0
    i, j = np.triu_indices(len(units), k=1)  # itertools.combinations order
    ratio = units[i] / units[j]
    real = truth[i] / truth[j]
    with np.errstate(divide="ignore", invalid="ignore"):
        correct = float(np.mean(truth[to_vp1] / units[to_vp1])) if to_vp1.any() else math.nan
    return {
        "abs": ErrorStats.of(abs_err, percentile),
        "rel": ErrorStats.of(rel_err, percentile),
        "vp1_abs": ErrorStats.of(abs_err[to_vp1], percentile),
        "vp1_rel": ErrorStats.of(rel_err[to_vp1], percentile),
        "pure_abs": ErrorStats.of(np.abs(ratio - real), percentile),
        "pure_rel": ErrorStats.of(np.abs(ratio - real) / real * 100.0, percentile),
        "correct_scale_vp1": correct,
    }


def _ragged_from_result(result: SystemResult) -> _Ragged:
    cars = result.cars
    counts = np.array([len(c.frames) for c in cars], dtype=np.int64)
    if len(cars) == 0:
        z = np.empty(0)
        e = np.empty(0, dtype=np.int64)
        return _Ragged(z, z, z, e, 0, e)
    pos = np.concatenate([c.pos for c in cars])
    frames = np.concatenate([c.frames for c in cars])
    owner = np.repeat(np.arange(len(cars)), counts)
    k = np.arange(len(owner)) - np.repeat(np.cumsum(counts) - counts, counts)
    return _Ragged(pos[:, 0], pos[:, 1], frames, owner, len(cars), k)


def evaluate(
    gt: GroundTruth,
    result: SystemResult,
    mode: str = "median",
    config: EvalConfig | None = None,
) -> BrnoEvaluation:
    """Score one system result against one recording's ground truth."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    cfg = config or EvalConfig()
    if not gt.cars:
        raise ValueError(f"{gt.source}: the ground truth has no cars; nothing to score against")
    cal = result.calibration
    if mode == "reported" and not any(c.speed_kmh is not None for c in result.cars):
        raise ValueError(f"{result.source}: mode 'reported' needs speed_kmh per car, and no car has one")
    fps = gt.fps
    lines = gt.measurement_lines
    gt_last = np.array([c.time_last for c in gt.cars])
    max_gt, min_gt = float(gt_last.max()), float(gt_last.min())

    cars = result.cars
    dropped: dict[str, int] = {"scalar_positions": len(result.scalar_position_ids)}
    first_time = np.array([c.frames[0] / fps for c in cars]) if cars else np.empty(0)
    early = first_time < max_gt
    dropped["first_seen_after_last_gt"] = int((~early).sum())
    tr = _ragged_from_result(result).select_tracks(early)
    kept_cars = [c for c, k in zip(cars, early, strict=True) if k]

    def keep(mask: np.ndarray, reason: str) -> None:
        nonlocal tr, kept_cars
        dropped[reason] = int((~mask).sum())
        tr = tr.select_tracks(mask)
        kept_cars = [c for c, k in zip(kept_cars, mask, strict=True) if k]

    b = cfg.border
    inside = (tr.x > b) & (tr.x < cfg.width - b) & (tr.y > b) & (tr.y < cfg.height - b)
    tr = tr.select_points(inside)
    keep(tr.counts() >= cfg.min_points, "too_few_points")
    lane = lane_of_points(tr.xy, gt.lane_div_lines)
    ok = tr.count_true(lane < 0) == 0
    lane = lane[ok[tr.owner]]
    keep(ok, "outside_lanes")
    bad = np.isin(lane, sorted(gt.invalid_lanes))
    keep(tr.count_true(bad) == 0, "in_invalid_lane")
    frame_ok = (tr.x >= 0) & (tr.x <= cfg.width) & (tr.y >= 0) & (tr.y <= cfg.height)
    btw = frame_ok & between_lines(tr.xy, lines[0], lines[-1])
    ok = tr.count_true(btw) >= cfg.min_between_lines
    btw = btw[ok[tr.owner]]
    keep(ok, "not_between_lines")

    # Crossings with the last line (start) and line 0 (end).
    start_xy, start_f = _crossings(tr, lines[-1], cfg.around)
    end_xy, end_f = _crossings(tr, lines[0], cfg.around)
    finite = np.all(np.isfinite(start_xy), axis=1) & np.all(np.isfinite(end_xy), axis=1)
    finite &= np.isfinite(start_f) & np.isfinite(end_f)
    end_lane = lane_of_points(np.where(finite[:, None], end_xy, 0.0), gt.lane_div_lines)
    start_lane = lane_of_points(np.where(finite[:, None], start_xy, 0.0), gt.lane_div_lines)
    good = finite & (end_lane >= 0) & (start_lane >= 0)
    n_errors = int((~good).sum())

    scale = cal.metres_per_unit
    with np.errstate(divide="ignore", invalid="ignore"):
        d_full = scale * np.linalg.norm(
            brno_plane_points(cal, np.where(finite[:, None], start_xy, 0.0))
            - brno_plane_points(cal, np.where(finite[:, None], end_xy, 0.0)),
            axis=1,
        )
        speed_full = d_full / (np.abs(end_f - start_f) / fps) * 3.6
        # Median mode: points i and i + offset of the same track.
        P = brno_plane_points(cal, tr.xy)
        pos_in = np.arange(len(tr.x)) - tr.starts()[tr.owner]
        k = cfg.point_offset
        i = np.nonzero(pos_in + k < tr.counts()[tr.owner])[0]
        seg = scale * np.linalg.norm(P[i] - P[i + k], axis=1)
        per_point = seg / (np.abs(tr.f[i] - tr.f[i + k]) / fps) * 3.6
    speed_median = _group_median(tr.owner[i], per_point, tr.n_tracks)
    speed_reported = _reported_speeds(kept_cars, tr, btw)

    measured = [
        MeasuredCar(
            int(kept_cars[t].car_id),
            int(end_lane[t]),
            float(start_f[t] / fps),
            float(end_f[t] / fps),
            float(speed_full[t]),
            float(speed_median[t]),
            float(speed_reported[t]),
        )
        for t in np.nonzero(good)[0]
    ]
    speed_of = {"full": speed_full, "median": speed_median, "reported": speed_reported}[mode][good]

    matches = _match(gt, measured, speed_of, cfg.max_time_diff)
    matched_ids = {m.car_id for m in matches if m.matched}
    t_last = np.array([m.time_last for m in measured])
    in_window = (t_last >= min_gt) & (t_last < max_gt) if measured else np.empty(0, dtype=bool)
    fps_count = sum(1 for m, w in zip(measured, in_window, strict=True) if w and m.car_id not in matched_ids)

    valid = [m for m in matches if m.valid]
    recall = sum(m.matched for m in valid) / len(valid) if valid else math.nan
    scored = [m for m in valid if m.matched]
    gt_speed = np.array([m.gt_speed for m in scored])
    speed = np.array([m.speed for m in scored], dtype=np.float64)
    abs_err = np.abs(gt_speed - speed)
    calib = calibration_errors(gt, cal, cfg.percentile)
    return BrnoEvaluation(
        mode=mode,
        n_gt=len(gt.cars),
        n_gt_valid=len(valid),
        n_system=len(cars) + len(result.scalar_position_ids),
        filtered_out=dropped,
        n_scored=tr.n_tracks,
        n_crossing_errors=n_errors,
        recall=recall,
        false_positives=fps_count + n_errors,
        speed_abs=ErrorStats.of(abs_err, cfg.percentile),
        speed_rel=ErrorStats.of(abs_err / gt_speed * 100.0 if len(scored) else abs_err, cfg.percentile),
        distance_abs=calib["abs"],
        distance_rel=calib["rel"],
        distance_vp1_abs=calib["vp1_abs"],
        distance_vp1_rel=calib["vp1_rel"],
        pure_calib_abs=calib["pure_abs"],
        pure_calib_rel=calib["pure_rel"],
        correct_scale_vp1=calib["correct_scale_vp1"],
        used_scale=scale,
        matches=matches,
        measured=measured,
    )


def _reported_speeds(kept_cars: list, tr: _Ragged, btw: np.ndarray) -> np.ndarray:
    """The system's own ``speed_kmh``: a per-car number as it is, or for per-frame values the
    value at the car's last filtered point between the measurement lines (its estimate as it
    leaves the measured stretch, the one that has seen the most of it)."""
    out = np.full(tr.n_tracks, np.nan)
    per_point = np.full(len(tr.x), np.nan)
    for t, car in enumerate(kept_cars):
        sp = car.speed_kmh
        if sp is None:
            continue
        if sp.size == 1:
            out[t] = sp[0]
        else:
            m = tr.owner == t
            per_point[m] = sp[tr.k[m]]
    use = np.nonzero(btw & np.isfinite(per_point))[0]
    order = use[np.lexsort((tr.f[use], tr.owner[use]))]
    if order.size:
        g = tr.owner[order]
        last = np.r_[g[1:] != g[:-1], True]  # last point of each group in frame order
        per_car = np.full(tr.n_tracks, np.nan)
        per_car[g[last]] = per_point[order[last]]
        out = np.where(np.isnan(out), per_car, out)
    return out


def _match(gt: GroundTruth, measured: list[MeasuredCar], speed: np.ndarray, max_dt: float) -> list[Match]:
    """Nearest end-crossing time in one of the GT car's lanes, if within ``max_dt``."""
    out: list[Match] = []
    if not measured:
        return [Match(c.car_id, c.valid, c.speed_kmh, False) for c in gt.cars]
    t_sys = np.array([m.time_last for m in measured])
    lane_sys = np.array([m.lane for m in measured])
    t_gt = np.array([c.time_last for c in gt.cars])
    n_lanes = max(int(lane_sys.max()), max((max(c.lanes, default=0) for c in gt.cars), default=0)) + 1
    member = np.zeros((len(gt.cars), n_lanes), dtype=bool)
    for gi, c in enumerate(gt.cars):
        member[gi, [ln for ln in c.lanes if ln >= 0]] = True
    dt = np.abs(t_sys[None, :] - t_gt[:, None])
    dt = np.where(member[:, lane_sys], dt, np.inf)
    best = np.argmin(dt, axis=1)  # first index on ties = file order, as a stable sort gives
    best_dt = dt[np.arange(len(gt.cars)), best]
    for gi, c in enumerate(gt.cars):
        if best_dt[gi] < max_dt:
            s = int(best[gi])
            out.append(
                Match(c.car_id, c.valid, c.speed_kmh, True, measured[s].car_id, float(speed[s]), float(best_dt[gi]))
            )
        else:
            out.append(Match(c.car_id, c.valid, c.speed_kmh, False))
    return out
