"""Pipeline speed: `analyze` frames per second on a 1080p scene against decoding alone (same run),
and the per-frame cost of tracking + kinematics + danger for 10, 30 and 100 vehicles.

    python bench/pipeline.py [--video V --calibration C] [--frames N] [--reps 3]
    python -m bench.pipeline --per-frame-only [--baseline OLD_CHECKOUT] [--reps 3]

Without --video it renders a 20 s 1080p `steady` scene first (cached in /tmp).  --per-frame-only
skips the video timings; --baseline DIR (e.g. ``git archive HEAD~1 | tar -x -C DIR``) times this file's workload on that
checkout's `service` in a subprocess, alternating with this one's, and prints medians over --reps
runs of each, so that both meet the same traffic and the same machine load.  The per-frame table is
the median of --reps rounds over the vehicle counts, with the lowest and highest total beside it.
Targets: analyze/decode ratio >= 0.5, analyze >= 25 fps, tracking+kinematics+danger < 5 ms at 30.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from service.calibration import Calibration
from service.calibration_file import load_calibration
from service.danger import DangerAnalyzer
from service.danger_config import DangerConfig
from service.events import EventEngine
from service.geometry import road_to_image
from service.kinematics import RoadKinematics
from service.pipeline import DANGER_HORIZONS
from service.safety import batch_from_state
from service.tracking import Tracker, TrackerConfig
from service.types import Detection


def decode_fps(video: Path, n: int) -> float:
    cap = cv2.VideoCapture(str(video))
    t0 = time.perf_counter()
    k = 0
    while k < n:
        ok, _ = cap.read()
        if not ok:
            break
        k += 1
    cap.release()
    return k / (time.perf_counter() - t0)


def analyze_fps(video: Path, cal: Calibration, n: int) -> tuple[float, dict]:
    from service.analyze import analyze_video
    from service.detect.base import make_detector

    with tempfile.TemporaryDirectory() as tmp:
        s = analyze_video(video, cal, make_detector("motion"), tmp, max_frames=n)
    return s.fps, s.timing_ms


def _vehicle_boxes(cal: Calibration, pos: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Image boxes and outlines of 4.5 x 1.8 x 1.5 m boxes standing at road positions `pos`."""
    dx = np.array([-2.25, 2.25])
    dy = np.array([-0.9, 0.9])
    dz = np.array([0.0, 1.5])
    off = np.array(np.meshgrid(dx, dy, dz, indexing="ij")).reshape(3, -1).T  # (8,3)
    pts = np.concatenate([pos, np.zeros((len(pos), 1))], axis=1)[:, None, :] + off[None]
    img = road_to_image(cal, pts.reshape(-1, 3)).reshape(len(pos), 8, 2)
    boxes = np.concatenate([img.min(axis=1), img.max(axis=1)], axis=1)
    hulls = [
        cv2.convexHull(p.astype(np.float32)).reshape(-1, 2).astype(np.float64) if np.all(np.isfinite(p)) else p
        for p in img
    ]
    return boxes, hulls


def per_frame_cost(cal: Calibration, n_vehicles: int, frames: int = 100) -> dict[str, float]:
    """ms per frame of tracker, kinematics (fixes and appearance shifts) and danger+events with n vehicles
    in view on 4 lanes.

    Steady, dense flow: two lanes each way, 25 m headways (0.9-1.1 s at the lanes' 22-28 m/s: close
    following, with a few tenths of a m/s between the vehicles of a lane, so they neither collide nor
    pass through one another), each lane a stretch that holds a quarter of the vehicles; one that
    leaves the stretch comes back at its other end as a new vehicle (a new track, while the old one
    coasts out and expires), so tracks of every age are in view at once, as a busy camera sees them.
    Frames are timed once the slowest vehicle has come round the whole stretch: ``track``,
    ``kinematics``, ``danger``, ``total`` are means over ``frames`` such frames and ``worst`` the
    costliest of them.  ``startup`` is the mean total of frames 10-109, while all n tracks start
    together and reach the danger map's fixes (``predict_min_obs``) at once, with the wide
    covariances of young tracks: what a worker pays once, when it starts on a busy road.
    """
    rng = np.random.default_rng(n_vehicles)
    lanes = np.array([9.3, 12.8, 17.3, 20.8])
    lane = np.arange(n_vehicles) % 4
    slot = np.arange(n_vehicles) // 4
    headway, x_start, dt = 25.0, 20.0, 0.04
    stretch = headway * max(1, math.ceil(n_vehicles / 4))
    lane_speed = rng.uniform(22, 28, 4)
    speed = (lane_speed[lane] + rng.uniform(-0.3, 0.3, n_vehicles)) * np.where(lane < 2, 1.0, -1.0)
    warmup = math.ceil(stretch / np.abs(speed).min() / dt) + 10
    startup = (10, 110)
    total_frames = max(warmup, startup[1]) + frames
    tracker = Tracker(TrackerConfig(report_coasting=5))
    kin = RoadKinematics()
    cfg = DangerConfig()
    analyzer = DangerAnalyzer(cfg)
    events = EventEngine(cfg, analyzer=analyzer)
    horizons = np.asarray(DANGER_HORIZONS)
    rel = np.array([[2.25, 0.9], [-2.25, 0.9], [-2.25, -0.9], [2.25, -0.9]])  # 4.5 x 1.8 m footprint
    cost = np.zeros((total_frames, 3))  # track, kinematics, danger+events
    prev_ids = np.zeros(0, dtype=np.int64)
    shift_cov = np.broadcast_to(np.diag([1e-4, 1e-4]), (n_vehicles, 2, 2))
    for f in range(total_frames):
        t = f * dt
        x = x_start + np.mod(headway * slot + speed * t, stretch)
        pos = np.column_stack([x, lanes[lane]])
        boxes, hulls = _vehicle_boxes(cal, pos)
        seen = np.all(np.isfinite(boxes), axis=1)  # a detector only reports what is in the picture
        dets = [
            Detection(box=b, score=0.9, cls="car", contour=h) for b, h, ok in zip(boxes, hulls, seen, strict=True) if ok
        ]
        pos = pos[seen]
        t0 = time.perf_counter()
        tracks = tracker.update(dets, t)
        t1 = time.perf_counter()
        if tracker.removed_ids:  # as the pipeline does: ended tracks leave the kinematics
            kin.forget(tracker.removed_ids)
        ids = np.array([tr.id for tr in tracks], dtype=np.int64)
        det_of = np.array([tr.extra["det_index"] if tr.extra.get("det_index") is not None else -1 for tr in tracks])
        meas = det_of >= 0
        if meas.any():
            kin.update(ids[meas], t, pos[det_of[meas]])
            # As the pipeline adds them: each vehicle's appearance shift since the last frame (its true shift
            # here, with the centimetre noise of `service.appearance_motion`), for those measured then too.
            again = meas & np.isin(ids, prev_ids)
            if again.any():
                shift = np.column_stack([speed[seen][det_of[again]] * dt, np.zeros(int(again.sum()))])
                kin.update_shift(ids[again], shift + rng.normal(0.0, 0.01, shift.shape), shift_cov[: again.sum()], dt)
            prev_ids = ids[meas]
        known = ids[np.isin(ids, kin.ids)]
        # As the pipeline builds it: one state and one prediction call (horizon 0 included).
        batch = batch_from_state(kin, known, np.broadcast_to(rel, (len(known), 4, 2)), ["car"] * len(known), horizons)
        t2 = time.perf_counter()
        if len(batch):
            measures = analyzer.update(f, t, batch)
            events.step(f, t, batch, measures)
        t3 = time.perf_counter()
        cost[f] = np.array([t1 - t0, t2 - t1, t3 - t2]) * 1e3
    steady = cost[total_frames - frames :]
    out = dict(zip(("track", "kinematics", "danger"), steady.mean(axis=0).tolist(), strict=True))
    out["total"] = float(steady.sum(axis=1).mean())
    out["worst"] = float(steady.sum(axis=1).max())
    out["startup"] = float(cost[startup[0] : startup[1]].sum(axis=1).mean())
    return out


# The child times this file's workload on the checkout named on its command line: `service` comes from
# there (first on sys.path), this bench module from here, so both runs meet the same traffic.
_CHILD = """
import importlib.util, json, sys
sys.path.insert(0, sys.argv[1])
spec = importlib.util.spec_from_file_location("crashcast_bench_pipeline", sys.argv[2])
bp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bp)
from service.calibration_file import load_calibration
print(json.dumps(bp.per_frame_cost(load_calibration(sys.argv[3]), int(sys.argv[4]))))
"""


def _cost_in(root: Path, calibration: Path, n: int) -> dict[str, float]:
    """`per_frame_cost` on the checkout at ``root``, in a fresh interpreter that imports its `service` only."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(root), __file__, str(calibration), str(n)],
        cwd=root,
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        raise RuntimeError(f"per_frame_cost in {root} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


_KEYS = ("track", "kinematics", "danger", "total", "worst", "startup")
_HEAD = "| track | kinematics | danger+events | total | worst frame | startup |"


def compare(calibration: Path, baseline: Path, reps: int, counts: tuple[int, ...] = (10, 30, 100)) -> None:
    """Median per-frame costs of ``baseline`` and of this checkout, runs alternated.

    Which of the two runs first alternates too, so that neither always gets the second slot of a
    back-to-back pair: with the order fixed, three comparisons of identical per-frame code read the
    second run 13-50 % slower at 10 and 30 vehicles, whichever code it was (the shared 2-core VM's
    noise is of that size).
    """
    here = Path(__file__).resolve().parents[1]
    runs: dict[tuple[str, int], list[dict[str, float]]] = {}
    pair = (("before", baseline), ("after", here))
    for r in range(reps):
        for i, n in enumerate(counts):
            for tag, root in pair if (r + i) % 2 == 0 else pair[::-1]:
                runs.setdefault((tag, n), []).append(_cost_in(root, calibration, n))
    print(f"per-frame cost (ms, median of {reps} alternated runs): before = {baseline}, after = {here}")
    print("| vehicles | run " + _HEAD)
    print("|---" * (2 + len(_KEYS)) + "|")
    for n in counts:
        for tag in ("before", "after"):
            med = {k: float(np.median([r[k] for r in runs[(tag, n)]])) for k in _KEYS}
            print(f"| {n} | {tag} | " + " | ".join(f"{med[k]:.2f}" for k in _KEYS) + " |")


def _print_costs(cal: Calibration, reps: int, counts: tuple[int, ...] = (10, 30, 100)) -> None:
    """Medians of ``reps`` rounds over all vehicle counts, and the spread of the totals.

    Rounds, not a count's runs back to back: this VM's noise comes in bursts of seconds, and a burst
    then slows one run of several counts rather than every run of one count.
    """
    runs: dict[int, list[dict[str, float]]] = {n: [] for n in counts}
    for _ in range(reps):
        for n in counts:
            runs[n].append(per_frame_cost(cal, n))
    print(f"(ms; medians of {reps} rounds over the vehicle counts; the totals' lowest and highest beside them)")
    print("| vehicles " + _HEAD + " total, low-high |")
    print("|---" * (2 + len(_KEYS)) + "|")
    for n in counts:
        med = {k: float(np.median([r[k] for r in runs[n]])) for k in _KEYS}
        totals = [r["total"] for r in runs[n]]
        cells = " | ".join(f"{med[k]:.2f}" for k in _KEYS)
        print(f"| {n} | {cells} | {min(totals):.2f}-{max(totals):.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--video", type=Path)
    ap.add_argument("--calibration", type=Path)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--per-frame-only", action="store_true", help="skip the video timings")
    ap.add_argument("--baseline", type=Path, help="an older checkout to compare the per-frame costs with")
    ap.add_argument("--reps", type=int, default=3, help="rounds of the per-frame costs (medians printed)")
    args = ap.parse_args()
    if args.reps < 1:
        ap.error(f"--reps must be at least 1, got {args.reps}")
    if args.baseline is not None and not (args.baseline / "service" / "danger_map.py").exists():
        ap.error(f"--baseline {args.baseline}: expected a crashcast checkout (with service/danger_map.py)")
    if args.video is None:
        from service.synth.render import render_scene
        from service.synth.scenes import make_scene

        scene_dir = Path(tempfile.gettempdir()) / "crashcast-bench-steady"
        if not (scene_dir / "video.mp4").exists():
            print("rendering a 20 s 1080p steady scene ...", flush=True)
            render_scene(make_scene("steady", seed=7, duration=20.0), scene_dir, progress=False)
        args.video, args.calibration = scene_dir / "video.mp4", scene_dir / "calibration.json"
    cal = load_calibration(args.calibration)
    if args.baseline is not None:
        compare(args.calibration, args.baseline, args.reps)
        return
    if args.per_frame_only:
        _print_costs(cal, args.reps)
        return
    dec = decode_fps(args.video, args.frames)
    ana, stages = analyze_fps(args.video, cal, args.frames)
    dec2 = decode_fps(args.video, args.frames)
    dec_mean = math.sqrt(dec * dec2)
    print(f"video: {args.video} ({args.frames} frames)")
    print(f"decode only:   {dec_mean:7.1f} fps (runs: {dec:.1f}, {dec2:.1f})")
    print(f"analyze:       {ana:7.1f} fps   ratio analyze/decode = {ana / dec_mean:.2f} (target >= 0.5)")
    print("analyze ms per frame by stage: " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
    print("\nper-frame cost of tracking + kinematics + danger (ms):")
    _print_costs(cal, args.reps)


if __name__ == "__main__":
    main()
