"""`crashcast eval`: score `analyze` output against the synthetic world's exact truth.

The paper's tables (distance, speed, position and speed prediction at 0.12 s and 0.24 s,
vehicle recall) plus precision, crash detection rate, lead time, false alarms per hour and
stopped-vehicle latency.  Matching follows the paper: per frame, estimated vehicles are
paired with true ones by position (Hungarian, gated); a track belongs to the true vehicle it
was paired with most often; a true vehicle is recalled when one track (one-to-one, Hungarian) was
paired with it in at least half of its measurable period (fully visible and not tiny: the
paper's "measurement area").  Predictions are also scored against what the track itself
reported at the horizon (`own_track_errors`): no truth needed, the only reference BrnoCompSpeed
(no position truth) gives, and it separates the predictor's error from the fixes' error.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.calibration_file import load_calibration
from service.danger_config import DangerConfig
from service.gaps import quads_touch
from service.geometry import road_distance, road_to_image
from service.output_folder import output_folder
from service.safety import VehicleBatch, pair_measures
from service.synth.truth import SceneTruth, VehicleTruth, load_truth

MATCH_GATE_M = 2.5  # an estimate further than this from a true footprint centre is not that vehicle
MIN_VISIBLE_FRAMES = 10  # true vehicles measurable for fewer frames are not counted in recall
# The "measurement area" (the paper's lidar zone): a vehicle counts in frames where it is fully
# visible and its silhouette is at least this fraction of the frame height tall and wide.
MIN_BOX_FRAC = 0.025
# Background subtraction learns the empty road first (the motion detector's warm-up); a live
# camera does this once at start-up, so recall is counted from then on.
WARMUP_S = 2.0
MIN_TRACK_FRAMES = 10  # shorter tracks are not counted in precision
WARMUP_OBS = 5  # the paper leaves out predictions from tracks with a shorter history
IOU_MIN = 0.5
CRASH_WINDOW_S = 5.0  # crash alerts within this of a true contact belong to it
CRASH_SITE_S = 60.0  # crash alerts this soon after a true crash, about no true crash, are at its site
STOPPED_LATENCY_S = 5.0
# A crash is in view when the camera saw both vehicles whole (fully visible) in the second before contact
# (a vehicle never seen whole has no measured course to predict from); a stopped vehicle, when any part
# of it is in the picture while it stands.  The others no camera can report.
CRASH_IN_VIEW_S = 1.0
CRASH_TYPES = ("crash_predicted", "crash_detected")
# Vehicles whose true speed varies less than this (std over their life) drive at a steady speed.
STEADY_SPEED_STD_KMH = 1.0
# A later estimate this close to the prediction is the prediction: the track had no fix in between.
SAME_ESTIMATE_M = 1e-6
# Distance bands (m along the road from the camera's foot) of the fixes' signed range error.
RANGE_BANDS_M = ((0.0, 30.0), (30.0, 60.0), (60.0, 90.0), (90.0, float("inf")))
RANGE_SCALE_FROM_M = 10.0  # the range error's ratio to the distance is taken beyond this distance
# A conflict alert is confirmed when its two vehicles, as the truth has them, were in conflict by the
# default thresholds within this of the alert's first report (it is raised once a measure is sustained).
CONFLICT_WINDOW_S = 1.0


@dataclass
class SceneScore:
    scene: str
    duration_s: float
    n_truth: int = 0
    n_recalled: int = 0
    n_tracks: int = 0
    n_tracks_matched: int = 0
    id_switches: int = 0
    speed_err: list[float] = field(default_factory=list)  # km/h per matched frame
    speed_err_last: list[float] = field(default_factory=list)  # paper: last smoothed speed vs mean truth speed
    speed_err_car: list[float] = field(default_factory=list)  # system.json's speed_kmh per car vs mean truth speed
    # ... vs the median true speed over the car's own frames in system.json (the same stretch of road: the
    # vehicle's mean speed includes what it did before and after the camera measured it)
    speed_err_car_own: list[float] = field(default_factory=list)
    # the same two, only for vehicles whose true speed hardly changes (the paper's highway setting)
    speed_err_last_steady: list[float] = field(default_factory=list)
    speed_err_car_steady: list[float] = field(default_factory=list)
    pos_err: list[float] = field(default_factory=list)
    # signed errors, which the absolute ones hide: km/h per matched frame (+ too fast), and per matched
    # frame (distance from the camera along the road, range error: + placed farther from the camera than
    # the truth, footprint length error along the road), all in metres
    speed_signed: list[float] = field(default_factory=list)
    range_rows: list[tuple[float, float, float]] = field(default_factory=list)
    pred_err: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    pred_speed_err: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    # the same predictions against the track's own later estimate (no truth needed: the only
    # reference BrnoCompSpeed offers, which has no position truth)
    pred_own_err: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    pred_own_speed_err: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    dist_along: list[float] = field(default_factory=list)  # relative errors
    dist_across: list[float] = field(default_factory=list)
    dist_along_abs: list[float] = field(default_factory=list)
    dist_across_abs: list[float] = field(default_factory=list)
    # The counted vehicles no track recalled, and why (`_missed`): the first thing to read when recall drops.
    missed: list[dict] = field(default_factory=list)
    crashes: list[dict] = field(default_factory=list)
    stopped: list[dict] = field(default_factory=list)
    false_crash_alerts: int = 0
    # crash alerts matched to no true crash but raised within CRASH_SITE_S after one: counted as that
    # crash's, not as false, yet shown, since they may pair a crashed car with passing traffic
    crash_site_alerts: int = 0
    conflicts: int = 0  # conflict incidents raised
    conflicts_confirmed: int = 0  # ... whose two vehicles were in conflict in the truth (`truth_conflict`)
    danger_t: list[float] = field(default_factory=list)
    danger_v: list[float] = field(default_factory=list)


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise ValueError(f"{path} is missing; expected the output folder of `crashcast analyze`")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _check_same_video(truth_dir: Path, analyze_dir: Path, truth: SceneTruth, states: list[dict]) -> None:
    """Refuse to score an analysis of another video: every figure would be silently wrong."""
    n_truth = round(truth.duration_s * truth.fps)
    if states and states[-1]["frame"] >= n_truth + 1:
        raise ValueError(
            f"{analyze_dir} has frames up to {states[-1]['frame']} but the scene in {truth_dir} has {n_truth}; "
            "expected the analyze output of this scene's video.mp4"
        )
    timing = analyze_dir / "timing.json"
    video = truth_dir / "video.mp4"
    if not (timing.exists() and video.exists()):
        return  # (older analyze output: no record of its video)
    seen = json.loads(timing.read_text()).get("video") or {}
    if seen.get("bytes") is not None and seen["bytes"] != video.stat().st_size:
        raise ValueError(
            f"{analyze_dir} analysed {seen.get('name')} of {seen['bytes']} bytes, not {video} "
            f"({video.stat().st_size} bytes); expected the analyze output of this scene's video"
        )


def track_series(states: list[dict]) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Each track's reported times, road positions (T, 2) and speeds (km/h), in time order."""
    rows: dict[int, list[tuple[float, float, float, float]]] = defaultdict(list)
    for st in states:
        for e in st["vehicles"]:
            rows[e["id"]].append((st["t"], e["x_m"], e["y_m"], e["speed_kmh"]))
    out = {}
    for tid, r in rows.items():
        a = np.array(sorted(r))
        out[tid] = (a[:, 0], a[:, 1:3], a[:, 3])
    return out


def own_track_errors(
    series: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    tid: int,
    t: float,
    p: np.ndarray | list[float],
    speed_kmh: float,
    tol_s: float,
) -> tuple[float, float] | None:
    """Position (m) and speed (km/h) error of a prediction for time ``t`` against what track ``tid``
    itself reported at that time (within ``tol_s``), or None when it reported nothing then.
    The speed prediction is the speed now (the paper's: constant speed over the horizon).  A track
    with no fix between now and then (coasting, or not measurable) reports the prediction itself
    then: such a pair is no test of the prediction and is left out too.
    """
    ts, xy, spd = series[tid]
    k = int(np.searchsorted(ts, t))
    cand = [j for j in (k - 1, k) if 0 <= j < len(ts)]
    j = min(cand, key=lambda j: abs(ts[j] - t)) if cand else None
    if j is None or abs(ts[j] - t) > tol_s:
        return None
    err = float(np.linalg.norm(np.asarray(p, dtype=float) - xy[j]))
    if err < SAME_ESTIMATE_M:
        return None  # no fix since the prediction: the track coasted, and reports that very prediction
    return err, abs(speed_kmh - float(spd[j]))


def _truth_table(truth: SceneTruth) -> dict[int, dict[int, int]]:
    """frame -> {vehicle id: index into its columnar lists}."""
    table: dict[int, dict[int, int]] = defaultdict(dict)
    for v in truth.vehicles:
        for k, f in enumerate(v.frame):
            table[f][v.id] = k
    return table


def _interp_truth(truth: SceneTruth) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return {
        v.id: (np.asarray(v.t), np.column_stack([v.x_m, v.y_m]), np.asarray(v.speed_kmh))
        for v in truth.vehicles
        if len(v.t) >= 2
    }


def score_scene(truth_dir: str | Path, analyze_dir: str | Path) -> SceneScore:
    truth_dir, analyze_dir = Path(truth_dir), Path(analyze_dir)
    truth = load_truth(truth_dir)
    states = _read_jsonl(analyze_dir / "states.jsonl")
    alerts = _read_jsonl(analyze_dir / "alerts.jsonl")
    _check_same_video(truth_dir, analyze_dir, truth, states)
    sc = SceneScore(scene=truth_dir.name or truth.scene, duration_s=truth.duration_s)
    table = _truth_table(truth)
    by_id = {v.id: v for v in truth.vehicles}
    series = _interp_truth(truth)
    own = track_series(states)
    t_of = {st["frame"]: st["t"] for st in states}

    # --- per-frame position matching -------------------------------------------------------
    pair_count: dict[tuple[int, int], int] = defaultdict(int)
    track_frames: dict[int, list[int]] = defaultdict(list)
    matches: list[tuple[int, dict, int, int]] = []  # (frame, est vehicle, truth id, truth index)
    near: dict[int, set[int]] = defaultdict(set)  # frames where some estimate lay within the gate of a vehicle
    for st in states:
        f = st["frame"]
        if st.get("danger_max") is not None:
            sc.danger_t.append(st["t"])
            sc.danger_v.append(st["danger_max"])
        est = st["vehicles"]
        for e in est:
            track_frames[e["id"]].append(f)
        present = table.get(f, {})
        if not est or not present:
            continue
        tids = list(present)
        tp = np.array([[by_id[i].x_m[present[i]], by_id[i].y_m[present[i]]] for i in tids])
        ep = np.array([[e["x_m"], e["y_m"]] for e in est])
        d = np.linalg.norm(ep[:, None, :] - tp[None, :, :], axis=2)
        for b in np.nonzero((d <= MATCH_GATE_M).any(axis=0))[0].tolist():
            near[tids[b]].add(f)
        r, c = linear_sum_assignment(np.where(d <= MATCH_GATE_M, d, 1e6))
        for a, b in zip(r.tolist(), c.tolist(), strict=True):
            if d[a, b] <= MATCH_GATE_M:
                pair_count[(est[a]["id"], tids[b])] += 1
                matches.append((f, est[a], tids[b], present[tids[b]]))

    # --- tracks to vehicles (temporal IoU, Hungarian) ----------------------------------------
    min_px = MIN_BOX_FRAC * truth.image_size[1]
    visible = {
        v.id: {
            f
            for f, ok, b in zip(v.frame, v.fully_visible, v.image_box, strict=True)
            if ok and b[2] - b[0] >= min_px and b[3] - b[1] >= min_px and f >= WARMUP_S * truth.fps
        }
        for v in truth.vehicles
    }
    counted = [vid for vid, fr in visible.items() if len(fr) >= MIN_VISIBLE_FRAMES]
    tracks = [tid for tid, fr in track_frames.items() if len(fr) >= MIN_TRACK_FRAMES]
    sc.n_truth = len(counted)
    sc.n_tracks = len(tracks)
    owner = {}
    for (tid, vid), n in pair_count.items():
        if n > owner.get(tid, (None, 0))[1]:
            owner[tid] = (vid, n)
    if counted and tracks:
        # Coverage of the vehicle's measurable period by the frames the track was paired with it.
        paired: dict[tuple[int, int], set[int]] = defaultdict(set)
        for f, e, vid, _ in matches:
            paired[(e["id"], vid)].add(f)
        iou = np.zeros((len(tracks), len(counted)))
        for a, tid in enumerate(tracks):
            for b, vid in enumerate(counted):
                fr = paired.get((tid, vid))
                if fr:
                    iou[a, b] = len(fr & visible[vid]) / len(visible[vid])
        r, c = linear_sum_assignment(-iou)
        ok = iou[r, c] >= IOU_MIN
        sc.n_recalled = int(ok.sum())
        recalled = {counted[b] for b in c[ok].tolist()}
        sc.missed = [
            _missed(by_id[vid], visible[vid], near[vid], {tid: iou[a, b] for a, tid in enumerate(tracks)})
            for b, vid in enumerate(counted)
            if vid not in recalled
        ]
    elif counted:
        sc.missed = [_missed(by_id[vid], visible[vid], near[vid], {}) for vid in counted]
    sc.n_tracks_matched = sum(1 for tid in tracks if tid in owner)
    vehicles_tracks: dict[int, set[int]] = defaultdict(set)
    for tid, (vid, _) in owner.items():
        if tid in tracks:
            vehicles_tracks[vid].add(tid)
    sc.id_switches = sum(len(s) - 1 for s in vehicles_tracks.values() if len(s) > 1)

    # --- speed, position, prediction errors ---------------------------------------------------
    seen: dict[int, int] = defaultdict(int)
    last: dict[int, tuple[float, int]] = {}
    for f, e, vid, k in matches:
        tid = e["id"]
        if owner.get(tid, (None,))[0] != vid:
            continue
        seen[tid] += 1
        if seen[tid] <= WARMUP_OBS:
            continue
        v = by_id[vid]
        sc.speed_err.append(abs(e["speed_kmh"] - v.speed_kmh[k]))
        sc.pos_err.append(float(np.hypot(e["x_m"] - v.x_m[k], e["y_m"] - v.y_m[k])))
        sc.speed_signed.append(e["speed_kmh"] - v.speed_kmh[k])
        away = 1.0 if v.x_m[k] >= 0 else -1.0  # x runs along the road from the camera's foot
        fp = e.get("footprint_m")
        length_err = float(np.ptp(np.asarray(fp)[:, 0]) - np.ptp(np.asarray(v.footprint_m[k])[:, 0])) if fp else np.nan
        sc.range_rows.append((abs(v.x_m[k]), away * (e["x_m"] - v.x_m[k]), length_err))
        last[tid] = (e["speed_kmh"], vid)
        ts, xy, spd = series[vid]
        t_now = v.t[k]
        for h, p in (e.get("pred") or {}).items():
            tf = t_now + float(h)
            if tf > ts[-1]:
                continue
            true = np.array([np.interp(tf, ts, xy[:, 0]), np.interp(tf, ts, xy[:, 1])])
            sc.pred_err[h].append(float(np.linalg.norm(np.asarray(p) - true)))
            sc.pred_speed_err[h].append(abs(e["speed_kmh"] - float(np.interp(tf, ts, spd))))
            mine = own_track_errors(own, tid, t_of[f] + float(h), p, e["speed_kmh"], 0.5 / truth.fps)
            if mine is not None:
                sc.pred_own_err[h].append(mine[0])
                sc.pred_own_speed_err[h].append(mine[1])
    steady = {vid for vid, v in by_id.items() if float(np.std(v.speed_kmh)) < STEADY_SPEED_STD_KMH}
    for speed, vid in last.values():
        err = abs(speed - float(np.mean(by_id[vid].speed_kmh)))
        sc.speed_err_last.append(err)
        if vid in steady:
            sc.speed_err_last_steady.append(err)
    system = analyze_dir / "system.json"
    if system.exists():  # the same cars: tracks that were their vehicle's after the warm-up
        cars = {c["id"]: c for c in json.loads(system.read_text()).get("cars", [])}
        for tid, (_, vid) in last.items():
            car = cars.get(tid, {})
            if car.get("speed_kmh") is None:
                continue
            err = abs(car["speed_kmh"] - float(np.mean(by_id[vid].speed_kmh)))
            sc.speed_err_car.append(err)
            if vid in steady:
                sc.speed_err_car_steady.append(err)
            true_own = _true_speed_over(by_id[vid], car.get("frames") or [])
            if true_own is not None:
                sc.speed_err_car_own.append(abs(car["speed_kmh"] - true_own))

    # --- distance measurement with the calibration analyze used ------------------------------
    _distances(sc, truth, truth_dir, analyze_dir)

    # --- crashes, false alarms, stopped vehicles ----------------------------------------------
    incidents: dict[str, dict] = {}
    for a in alerts:
        incidents.setdefault(a["id"], a)  # first report of each incident
    crash_alerts = [a for a in incidents.values() if a["type"] in CRASH_TYPES]
    used: set[str] = set()
    for col in truth.collisions:
        pair = set(col.vehicles)
        mine = []
        for a in crash_alerts:
            mapped = {owner.get(v, (None,))[0] for v in a["vehicles"]}
            near = np.hypot(a["location_m"][0] - col.location_m[0], a["location_m"][1] - col.location_m[1]) < 10.0
            if abs(a["t"] - col.t) <= CRASH_WINDOW_S and (mapped & pair or near):
                mine.append(a)
                used.add(a["id"])
        pred = [a["t"] for a in mine if a["type"] == "crash_predicted" and a["t"] <= col.t]
        det = [a["t"] for a in mine if a["type"] == "crash_detected" and a["t"] >= col.t - 0.5]
        sc.crashes.append(
            {
                "t": col.t,
                "type": col.type,
                "in_view": all(seen_during(by_id[v], col.t - CRASH_IN_VIEW_S, col.t) for v in col.vehicles),
                "predicted": bool(pred),
                "lead_time_s": (col.t - min(pred)) if pred else None,
                "detected": bool(det),
                "detect_delay_s": (min(det) - col.t) if det else None,
            }
        )
    # Crash alerts about vehicles already stopped after a true crash are the same incident.
    after = [c.t for c in truth.collisions]
    unmatched = [a for a in crash_alerts if a["id"] not in used]
    at_site = [a for a in unmatched if any(0 <= a["t"] - t0 <= CRASH_SITE_S for t0 in after)]
    sc.false_crash_alerts = len(unmatched) - len(at_site)
    sc.crash_site_alerts = len(at_site)
    cfg = DangerConfig()
    # Which true vehicle each track was at the time (a track that went on with another vehicle has
    # one owner overall but was this one then): its per-frame pairing nearest the alert, else its owner.
    paired_at = {(f, e["id"]): vid for f, e, vid, _ in matches}
    w = round(CONFLICT_WINDOW_S * truth.fps)

    def vehicle_at(track: int, t: float) -> int | None:
        f0 = round(t * truth.fps)
        for df in sorted(range(-w, w + 1), key=abs):
            vid = paired_at.get((f0 + df, track))
            if vid is not None:
                return vid
        return owner.get(track, (None,))[0]

    for a in incidents.values():
        if a["type"] != "conflict":
            continue
        sc.conflicts += 1
        pair = [vehicle_at(v, a["t"]) for v in a["vehicles"]]
        if None not in pair and pair[0] != pair[1]:
            sc.conflicts_confirmed += truth_conflict(by_id[pair[0]], by_id[pair[1]], a["t"], truth.fps, cfg)
    stopped_alerts = [a for a in incidents.values() if a["type"] == "stopped_vehicle"]
    for s in truth.stopped:
        hits = [
            a["t"] - s.t_stop
            for a in stopped_alerts
            if a["t"] >= s.t_stop - 1.0
            and (
                owner.get(a["vehicles"][0], (None,))[0] == s.id
                or np.hypot(a["location_m"][0] - s.location_m[0], a["location_m"][1] - s.location_m[1]) < 6.0
            )
        ]
        sc.stopped.append(
            {
                "id": s.id,
                "reason": s.reason,
                "latency_s": min(hits) if hits else None,
                "in_view": seen_during(by_id[s.id], s.t_stop, np.inf, whole=False),
                "visible_frac": _visible_while(by_id[s.id], s.t_stop, s.t_stop + STOPPED_LATENCY_S),
            }
        )
    return sc


def _visible_while(v: VehicleTruth, t0: float, t1: float) -> float:
    """The median fraction of true vehicle ``v`` in view over its frames in [t0, t1) (0 if it had none):
    a wreck standing behind the other, or at the frame's corner, is in the picture but mostly hidden."""
    t = np.asarray(v.t)
    sel = (t >= t0) & (t < t1)
    return round(float(np.median(np.asarray(v.visible_frac)[sel])), 3) if sel.any() else 0.0


def _true_speed_over(v: VehicleTruth, frames: Sequence[int]) -> float | None:
    """The vehicle's median true speed (km/h) over ``frames``, those of them it was in; None if none."""
    index = {f: k for k, f in enumerate(v.frame)}
    speeds = [v.speed_kmh[index[f]] for f in frames if f in index]
    return float(np.median(speeds)) if speeds else None


def _missed(v: VehicleTruth, visible: set[int], near: set[int], cover: dict[int, float]) -> dict:
    """Why vehicle ``v`` was not recalled.  ``not_estimated``: for most of its measurable frames
    (``visible``) no estimate lay within the gate of it (not detected, merged with another vehicle into one
    box placed between them, or not measured): the detector's or the measurement's miss.  ``fragmented``:
    estimates were there, but no one track was paired with it for half of its measurable time (split
    between tracks, handed to a neighbour's track, or its track recalled another vehicle): the tracker's.
    ``cover``: the fraction of its measurable frames each track was paired with it."""
    frames = sorted(visible)
    k0, k1 = v.frame.index(frames[0]), v.frame.index(frames[-1])
    near_frac = len(near & visible) / len(visible)
    best = sorted(((round(float(x), 3), tid) for tid, x in cover.items() if x > 0), reverse=True)[:3]
    return {
        "id": v.id,
        "kind": v.kind,
        "frames": [frames[0], frames[-1]],
        "measurable_frames": len(frames),
        "x_m": [round(v.x_m[k0], 1), round(v.x_m[k1], 1)],
        "near_fraction": round(near_frac, 3),
        "tracks": [{"id": tid, "cover": x} for x, tid in best],
        "reason": "not_estimated" if near_frac < IOU_MIN else "fragmented",
    }


def seen_during(v: VehicleTruth, t0: float, t1: float, whole: bool = True) -> bool:
    """Whether true vehicle ``v`` was in view in some frame at a time in [t0, t1): fully visible, or
    with ``whole`` False, any part of it."""
    t = np.asarray(v.t)
    seen = np.asarray(v.fully_visible, dtype=bool) if whole else np.asarray(v.visible_frac) > 0.0
    return bool(np.any(seen & (t >= t0) & (t < t1)))


def truth_conflict(va: VehicleTruth, vb: VehicleTruth, t: float, fps: float, cfg: DangerConfig) -> bool:
    """Whether two true vehicles were in conflict within `CONFLICT_WINDOW_S` of ``t``: their true TTC at or
    under ``ttc_s``, their DRAC at or over ``drac_mps2`` while following, or one's footprint where the
    other's was at most ``pet_s`` before (PET); measured as the alerts measure them, on the true states."""
    w, lag = round(CONFLICT_WINDOW_S * fps), round(cfg.pet_s * fps)
    centre = round(t * fps)
    vs = (va, vb)
    at = [{f: k for k, f in enumerate(v.frame)} for v in vs]  # frame -> entry (list.index is a scan each)
    both = [(at[0][f], at[1][f]) for f in range(centre - w, centre + w + 1) if f in at[0] and f in at[1]]
    for k in both:
        heading = np.radians([vs[i].heading[k[i]] for i in (0, 1)])
        speed = np.array([vs[i].speed_kmh[k[i]] for i in (0, 1)]) / 3.6
        batch = VehicleBatch.from_kinematics(
            np.array([0, 1]),
            [[vs[i].x_m[k[i]], vs[i].y_m[k[i]]] for i in (0, 1)],
            speed[:, None] * np.column_stack([np.cos(heading), np.sin(heading)]),
            np.array([vs[i].footprint_m[k[i]] for i in (0, 1)], dtype=np.float64),
        )
        pm = pair_measures(batch, cfg)
        if pm.ttc[0, 1] <= cfg.ttc_s or (pm.angle[0, 1] < cfg.rear_end_max_deg and pm.drac[0, 1] >= cfg.drac_mps2):
            return True
    # PET: either vehicle on a place the other covered at most pet_s before
    pairs = [
        (vs[a].footprint_m[at[a][f1]], vs[1 - a].footprint_m[at[1 - a][f]])
        for a in (0, 1)
        for f in range(centre - w, centre + w + 1)
        if f in at[1 - a]
        for f1 in range(f - lag, f)
        if f1 in at[a]
    ]
    if not pairs:
        return False
    q = np.asarray(pairs, dtype=np.float64)  # (P, 2, 4, 2)
    return bool(quads_touch(q[:, 0], q[:, 1]).any())


def _distances(sc: SceneScore, truth: SceneTruth, truth_dir: Path, analyze_dir: Path) -> None:
    """Table 1: distances between true road points, measured with the calibration analyze used."""
    exact = load_calibration(truth_dir / "calibration.json")
    sysfile = analyze_dir / "system.json"
    used = json.loads(sysfile.read_text())["camera_calibration"] if sysfile.exists() else None
    if used is None:
        return
    from service.calibration_file import calibration_from_dict

    cal = calibration_from_dict(used)
    rng = np.random.default_rng(0)
    pts = np.array([[x, y] for v in truth.vehicles for x, y in zip(v.x_m[::10], v.y_m[::10], strict=True)])
    if len(pts) < 4:
        return
    a, b = pts[rng.integers(0, len(pts), 2000)], pts[rng.integers(0, len(pts), 2000)]
    d_true = np.linalg.norm(a - b, axis=1)
    dx, dy = np.abs(a[:, 0] - b[:, 0]), np.abs(a[:, 1] - b[:, 1])
    keep = d_true > 2.0
    ia, ib = road_to_image(exact, a), road_to_image(exact, b)
    inside = np.all((ia >= 0) & (ia < truth.image_size) & (ib >= 0) & (ib < truth.image_size), axis=1)
    keep &= inside
    d_est = road_distance(cal, np.hstack([ia, ib]))
    keep &= np.isfinite(d_est)
    err = np.abs(d_est - d_true)
    along, across = keep & (dx > 3 * dy), keep & (dy > 3 * dx)
    sc.dist_along = (err[along] / d_true[along]).tolist()
    sc.dist_across = (err[across] / d_true[across]).tolist()
    sc.dist_along_abs = err[along].tolist()
    sc.dist_across_abs = err[across].tolist()


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "median": None, "n": 0}
    a = np.asarray(values)
    return {
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "n": int(a.size),
    }


def range_bias(rows: list[tuple[float, float, float]]) -> dict:
    """Signed range error of the fixes by distance from the camera (rows: distance, range error, length error).

    ``bands``: the median range and footprint-length errors in each of `RANGE_BANDS_M`; ``scale``: the
    median of the range error over the distance, beyond `RANGE_SCALE_FROM_M` (nearer, a few centimetres
    make a large ratio).  A position error that grows with the distance, as a scale error does, biases
    every speed by that fraction: a scale of -0.015 reads 100 km/h as about 98.5, which no filtering
    removes.  (A median: a least-squares slope follows the few far estimates that are metres off.)
    """
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
    bands = []
    for lo, hi in RANGE_BANDS_M:
        m = (a[:, 0] >= lo) & (a[:, 0] < hi)
        lengths = a[m, 2][np.isfinite(a[m, 2])]
        bands.append(
            {
                "from_m": lo,
                "to_m": hi if np.isfinite(hi) else None,
                "n": int(m.sum()),
                "range_m": float(np.median(a[m, 1])) if m.any() else None,
                "length_m": float(np.median(lengths)) if lengths.size else None,
            }
        )
    far = a[:, 0] >= RANGE_SCALE_FROM_M
    scale = float(np.median(a[far, 1] / a[far, 0])) if far.any() else None
    return {"bands": bands, "scale": scale}


def _signed_stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "median": None}
    return {"mean": float(np.mean(values)), "median": float(np.median(values))}


def _reported_in_time(stopped: dict) -> bool:
    return stopped["latency_s"] is not None and stopped["latency_s"] <= STOPPED_LATENCY_S


def summarise(scores: list[SceneScore]) -> dict:
    def cat(name: str) -> list[float]:
        return [x for s in scores for x in getattr(s, name)]

    def cat_h(name: str, h: str) -> list[float]:
        return [x for s in scores for x in getattr(s, name).get(h, [])]

    n_truth = sum(s.n_truth for s in scores)
    n_tracks = sum(s.n_tracks for s in scores)
    crashes = [c for s in scores for c in s.crashes]
    stopped = [x for s in scores for x in s.stopped]
    steady = [s for s in scores if not s.crashes]
    hours_steady = sum(s.duration_s for s in steady) / 3600.0
    hours = sum(s.duration_s for s in scores) / 3600.0
    leads = [c["lead_time_s"] for c in crashes if c["lead_time_s"] is not None]
    missed = [m for s in scores for m in s.missed]
    return {
        "scenes": [s.scene for s in scores],
        "vehicle_recall": (sum(s.n_recalled for s in scores) / n_truth) if n_truth else None,
        "precision": (sum(s.n_tracks_matched for s in scores) / n_tracks) if n_tracks else None,
        "id_switches": sum(s.id_switches for s in scores),
        "speed_abs_kmh": _stats(cat("speed_err")),
        "speed_last_abs_kmh": _stats(cat("speed_err_last")),
        "speed_car_abs_kmh": _stats(cat("speed_err_car")),
        "speed_car_own_abs_kmh": _stats(cat("speed_err_car_own")),
        "speed_last_abs_kmh_steady": _stats(cat("speed_err_last_steady")),
        "speed_car_abs_kmh_steady": _stats(cat("speed_err_car_steady")),
        "position_abs_m": _stats(cat("pos_err")),
        "speed_signed_kmh": _signed_stats(cat("speed_signed")),
        "range_bias": range_bias(cat("range_rows")),
        "prediction_abs_m": {h: _stats(cat_h("pred_err", h)) for h in ("0.12", "0.24")},
        "prediction_speed_abs_kmh": {h: _stats(cat_h("pred_speed_err", h)) for h in ("0.12", "0.24")},
        "prediction_own_abs_m": {h: _stats(cat_h("pred_own_err", h)) for h in ("0.12", "0.24")},
        "prediction_own_speed_abs_kmh": {h: _stats(cat_h("pred_own_speed_err", h)) for h in ("0.12", "0.24")},
        "distance_rel_along": _stats(cat("dist_along")),
        "distance_rel_across": _stats(cat("dist_across")),
        "distance_abs_along_m": _stats(cat("dist_along_abs")),
        "distance_abs_across_m": _stats(cat("dist_across_abs")),
        "crashes": len(crashes),
        "crashes_predicted": sum(c["predicted"] for c in crashes),
        "crashes_in_view": sum(c["in_view"] for c in crashes),
        "crashes_in_view_predicted": sum(c["predicted"] for c in crashes if c["in_view"]),
        "crashes_detected": sum(c["detected"] for c in crashes),
        "crash_lead_time_s": _stats(leads),
        "min_lead_time_s": min(leads) if leads else None,
        "false_crash_alerts": sum(s.false_crash_alerts for s in scores),
        "crash_site_alerts": sum(s.crash_site_alerts for s in scores),
        "conflicts": sum(s.conflicts for s in scores),
        "conflicts_confirmed": sum(s.conflicts_confirmed for s in scores),
        "false_crash_alerts_per_hour": (sum(s.false_crash_alerts for s in scores) / hours) if hours else None,
        "false_crash_alerts_per_hour_steady": (sum(s.false_crash_alerts for s in steady) / hours_steady)
        if hours_steady
        else None,
        "missed": len(missed),
        "missed_not_estimated": sum(m["reason"] == "not_estimated" for m in missed),
        "missed_fragmented": sum(m["reason"] == "fragmented" for m in missed),
        "stopped_vehicles": len(stopped),
        "stopped_reported_within_5s": sum(1 for x in stopped if _reported_in_time(x)),
        "stopped_in_view": sum(x["in_view"] for x in stopped),
        "stopped_in_view_reported_within_5s": sum(1 for x in stopped if x["in_view"] and _reported_in_time(x)),
        "stopped_half_visible": sum(x["visible_frac"] >= 0.5 for x in stopped),
        "stopped_half_visible_reported_within_5s": sum(
            1 for x in stopped if x["visible_frac"] >= 0.5 and _reported_in_time(x)
        ),
        "per_scene": [
            {
                "scene": s.scene,
                "recall": s.n_recalled / s.n_truth if s.n_truth else None,
                "precision": s.n_tracks_matched / s.n_tracks if s.n_tracks else None,
                "speed_mean_kmh": _stats(s.speed_err)["mean"],
                "pred012_mean_m": _stats(s.pred_err.get("0.12", []))["mean"],
                "crashes": s.crashes,
                "stopped": s.stopped,
                "false_crash_alerts": s.false_crash_alerts,
                "missed": s.missed,
            }
            for s in scores
        ],
    }


def _fmt(v: float | None, pct: bool = False, nd: int = 3) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.2f} %" if pct else f"{v:.{nd}f}"


def markdown_table(summary: dict) -> str:
    s = summary
    rows = [
        ("Vehicle recall", _fmt(s["vehicle_recall"], True), "", "94.0 %"),
        ("Precision", _fmt(s["precision"], True), "", "-"),
        (
            "Distance along the road, relative",
            _fmt(s["distance_rel_along"]["mean"], True),
            _fmt(s["distance_rel_along"]["median"], True),
            "1.80 % / 1.42 %",
        ),
        (
            "Distance across the road, relative",
            _fmt(s["distance_rel_across"]["mean"], True),
            _fmt(s["distance_rel_across"]["median"], True),
            "2.06 % / 2.07 %",
        ),
        (
            "Speed, per frame (km/h)",
            _fmt(s["speed_abs_kmh"]["mean"]),
            _fmt(s["speed_abs_kmh"]["median"]),
            "-",
        ),
        (
            "Speed at last appearance (km/h)",
            _fmt(s["speed_last_abs_kmh"]["mean"]),
            _fmt(s["speed_last_abs_kmh"]["median"]),
            "2.77 / 1.86",
        ),
        (
            "Speed per car, `system.json` (median of its settled frames; km/h)",
            _fmt(s["speed_car_abs_kmh"]["mean"]),
            _fmt(s["speed_car_abs_kmh"]["median"]),
            "-",
        ),
        (
            "Speed per car against its true speed over the same frames (km/h)",
            _fmt(s["speed_car_own_abs_kmh"]["mean"]),
            _fmt(s["speed_car_own_abs_kmh"]["median"]),
            "-",
        ),
        ("Position (m)", _fmt(s["position_abs_m"]["mean"]), _fmt(s["position_abs_m"]["median"]), "-"),
        (
            "Position prediction +0.12 s (m)",
            _fmt(s["prediction_abs_m"]["0.12"]["mean"]),
            _fmt(s["prediction_abs_m"]["0.12"]["median"]),
            "0.243 / 0.174",
        ),
        (
            "Position prediction +0.24 s (m)",
            _fmt(s["prediction_abs_m"]["0.24"]["mean"]),
            _fmt(s["prediction_abs_m"]["0.24"]["median"]),
            "0.356 / 0.326",
        ),
        (
            "Speed prediction +0.12 s (km/h)",
            _fmt(s["prediction_speed_abs_kmh"]["0.12"]["mean"]),
            _fmt(s["prediction_speed_abs_kmh"]["0.12"]["median"]),
            "2.53 / 1.84",
        ),
        (
            "Speed prediction +0.24 s (km/h)",
            _fmt(s["prediction_speed_abs_kmh"]["0.24"]["mean"]),
            _fmt(s["prediction_speed_abs_kmh"]["0.24"]["median"]),
            "3.01 / 2.50",
        ),
    ]
    own_rows = (
        ("prediction_own_abs_m", "Position", "position (m)", ("0.243 / 0.174", "0.356 / 0.326")),
        ("prediction_own_speed_abs_kmh", "Speed", "speed (km/h)", ("2.53 / 1.84", "3.01 / 2.50")),
    )
    for key, what, later, papers in own_rows:
        for h, paper in zip(("0.12", "0.24"), papers, strict=True):
            own = s[key][h]
            label = f"{what} prediction +{h} s, against the track's own later {later}"
            rows.append((label, _fmt(own["mean"]), _fmt(own["median"]), paper))
    lines = ["| measure | mean | median | paper (mean / median) |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines.append("")
    lines.append(
        f"Crashes: {s['crashes']}, predicted before contact {s['crashes_predicted']} "
        f"({s['crashes_in_view_predicted']} of the {s['crashes_in_view']} whose two vehicles were seen whole in "
        f"the second before contact), "
        f"detected {s['crashes_detected']}; lead time min {_fmt(s['min_lead_time_s'], nd=2)} s, "
        f"mean {_fmt(s['crash_lead_time_s']['mean'], nd=2)} s. "
        f"False crash alerts: {s['false_crash_alerts']} "
        f"({_fmt(s['false_crash_alerts_per_hour_steady'], nd=1)} per camera-hour on crash-free scenes; "
        f"{s['crash_site_alerts']} more at a crash site within {CRASH_SITE_S:g} s of the crash, about no true crash). "
        f"Stopped vehicles reported within 5 s: {s['stopped_reported_within_5s']}/{s['stopped_vehicles']} "
        f"({s['stopped_in_view_reported_within_5s']} of the {s['stopped_in_view']} in the picture while they stood, "
        f"{s['stopped_half_visible_reported_within_5s']} of the {s['stopped_half_visible']} at least half in view "
        f"over their first {STOPPED_LATENCY_S:g} s standing). "
        f"Id switches: {s['id_switches']}. "
        f"Vehicles missed: {s['missed']}, {s['missed_not_estimated']} of them with no estimate near them for half "
        f"their measurable time, {s['missed_fragmented']} near an estimate but on no one track for half of it "
        f"(eval.json lists them per scene). "
        f"Conflicts: {s['conflicts']}, {s['conflicts_confirmed']} of them between vehicles in conflict in the truth "
        f"(TTC, DRAC or PET past the default thresholds within {CONFLICT_WINDOW_S:g} s). "
        f"Vehicles at a steady speed (true std < {STEADY_SPEED_STD_KMH:g} km/h): speed per car "
        f"{_fmt(s['speed_car_abs_kmh_steady']['mean'])} / {_fmt(s['speed_car_abs_kmh_steady']['median'])} km/h, "
        f"at last appearance {_fmt(s['speed_last_abs_kmh_steady']['mean'])} / "
        f"{_fmt(s['speed_last_abs_kmh_steady']['median'])} km/h (mean / median)."
    )
    lines.append("")
    lines.append(_range_line(s))
    return "\n".join(lines)


def _range_line(s: dict) -> str:
    """The signed errors in words: where the fixes sit against the truth, and the speed bias that follows."""
    rb = s["range_bias"]
    bands = [b for b in rb["bands"] if b["n"]]
    if not bands:
        return "Signed errors: no matched frames."

    def span(b: dict) -> str:
        return f"{b['from_m']:g}-{b['to_m']:g} m" if b["to_m"] is not None else f"beyond {b['from_m']:g} m"

    rng = ", ".join(f"{span(b)} {b['range_m']:+.2f}" for b in bands)
    length = ", ".join(f"{span(b)} {b['length_m']:+.2f}" for b in bands if b["length_m"] is not None)
    scale = f"{100 * rb['scale']:+.2f} %" if rb["scale"] is not None else "-"
    sp = s["speed_signed_kmh"]
    return (
        f"Signed errors (estimate - truth): range from the camera along the road, median m by distance: {rng}; "
        f"median {scale} of the distance. Footprint length, median m: {length}. "
        f"Speed per frame {_fmt(sp['mean'], nd=2)} / {_fmt(sp['median'], nd=2)} km/h (mean / median)."
    )


def plots(scores: list[SceneScore], out_dir: str | Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = output_folder(out_dir, "the plots")
    paths = []
    err = [x for s in scores for x in s.speed_err]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(err, bins=60, range=(0, max(3.0, float(np.percentile(err, 99))) if err else 3.0))
    ax.set_xlabel("absolute speed error (km/h)")
    ax.set_ylabel("vehicle-frames")
    ax.set_title("Speed error, all scenes")
    fig.tight_layout()
    paths.append(out / "speed_error_hist.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(len(scores), 1, figsize=(8, 1.4 * len(scores) + 0.6), sharex=False, squeeze=False)
    for ax, s in zip(axes[:, 0], scores, strict=True):
        ax.plot(s.danger_t, s.danger_v, lw=0.8)
        for c in s.crashes:
            ax.axvline(c["t"], color="r", ls="--", lw=1)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(s.scene, rotation=0, ha="right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s); red: true contact")
    fig.suptitle("Peak danger-map value over time")
    fig.tight_layout()
    paths.append(out / "danger_over_time.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


def scene_pairs(truth_root: Path, analyze_root: Path) -> list[tuple[Path, Path]]:
    """A scene folder and its analyze folder, or a suite: sub-folders matched by name."""
    for what, path, cmd in (("truth", truth_root, "synth"), ("analyze", analyze_root, "analyze")):
        if not path.is_dir():
            raise ValueError(f"{what} folder {path} does not exist; expected a folder of `crashcast {cmd}` output")
    if (truth_root / "truth.json").exists():
        return [(truth_root, analyze_root)]
    pairs = []
    for sub in sorted(p for p in truth_root.iterdir() if (p / "truth.json").exists()):
        if (analyze_root / sub.name / "states.jsonl").exists():
            pairs.append((sub, analyze_root / sub.name))
    if not pairs:
        raise ValueError(
            f"no scenes to score: {truth_root} holds no truth.json (nor sub-folders with one matched in {analyze_root})"
        )
    return pairs
