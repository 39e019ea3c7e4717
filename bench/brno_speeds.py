"""Real speeds on BrnoCompSpeed: eval-brno on the published result files, then crashcast's
own road-plane kinematics over the same image tracks, scored the same way.  No video needed.

For each published result (FullACC = ``system_dubska_bmvc14.json``, OptCalib =
``system_dubska_optimal_calib.json``, recording session0_center):

* the file as published, ``median`` (the dataset's default) and ``full`` modes;
* the same tracks projected to the road with the file's calibration, run through
  ``service.kinematics`` (causal ``RoadKinematics`` with the cv, ca and smooth models, and
  the offline cv smoother with its backward pass), written back as posX/posY plus
  per-frame ``speed_kmh``, and scored in ``median`` and ``full`` mode (the evaluator's own
  speed from crashcast's positions) and ``reported`` mode (crashcast's own speed: its
  per-frame ``speed_kmh`` at the car's last point between the measurement lines).

Only the tracks first seen before the last ground-truth crossing are re-estimated (the
evaluator's first filter drops all others, and each track's filter is independent, so
the scores are the same); ``--all-tracks`` runs every track (about 60 times slower).

    python bench/brno_speeds.py [--data ../shared/data/brnocompspeed] [--out DIR] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from service.brno import (
    evaluate,
    load_ground_truth,
    load_system_result,
    system_result_from_dict,
    system_result_to_dict,
)
from service.brno.tracks import rerun_kinematics
from service.kinematics import KinematicsConfig

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "brnocompspeed"
FILES = {"FullACC": "system_dubska_bmvc14.json", "OptCalib": "system_dubska_optimal_calib.json"}
VARIANTS = (("cv", False), ("ca", False), ("smooth", False), ("cv", True))
HEADER = (
    "| tracks | mode | matched | recall | false pos. | mean [km/h] | median [km/h] | 95 % [km/h] "
    "| worst [km/h] | mean [%] | median [%] |\n|---|---|---|---|---|---|---|---|---|---|---|"
)


def _row(name: str, ev) -> str:  # noqa: ANN001
    a, r = ev.speed_abs, ev.speed_rel
    return (
        f"| {name} | {ev.mode} | {a.n} | {ev.recall:.3f} | {ev.false_positives} | {a.mean:.2f} | {a.median:.2f} "
        f"| {a.p95:.2f} | {a.worst:.2f} | {r.mean:.2f} | {r.median:.2f} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the brnocompspeed folder")
    ap.add_argument("--recording", default="session0_center")
    ap.add_argument("--out", type=Path, default=None, help="write crashcast's re-estimated result JSONs here")
    ap.add_argument("--json", type=Path, default=None, help="write all figures to this JSON file")
    ap.add_argument("--all-tracks", action="store_true", help="re-estimate every track, not only scorable ones")
    args = ap.parse_args(argv)
    rec = args.data / "results" / args.recording
    gt_path = args.data / args.recording / "gt_data.pkl"
    if not gt_path.exists() or not rec.is_dir():
        print(f"error: need {gt_path} and {rec}/ (BrnoCompSpeed data)", file=sys.stderr)
        return 2
    gt = load_ground_truth(gt_path)
    figures: dict = {}
    for label, fname in FILES.items():
        result = load_system_result(rec / fname)
        last_gt = max(c.time_last for c in gt.cars)
        scorable = (
            result
            if args.all_tracks
            else replace(result, cars=tuple(c for c in result.cars if c.frames[0] / gt.fps < last_gt))
        )
        rows = [HEADER]
        figures[label] = {}
        for mode in ("median", "full"):
            ev = evaluate(gt, result, mode)
            rows.append(_row(f"{label} as published", ev))
            figures[label][f"published/{mode}"] = ev.to_dict()
        for model, offline in VARIANTS:
            name = f"crashcast {model}" + (" offline (RTS)" if offline and model != "smooth" else "")
            t0 = time.perf_counter()
            new, stats = rerun_kinematics(scorable, gt.fps, KinematicsConfig(model=model), offline=offline)
            took = time.perf_counter() - t0
            # Through the file format, exactly as a user's system.json would arrive.
            as_file = system_result_to_dict(new)
            if args.out:
                args.out.mkdir(parents=True, exist_ok=True)
                suffix = f"{model}{'_offline' if offline else ''}"
                (args.out / f"{fname.removesuffix('.json')}_crashcast_{suffix}.json").write_text(json.dumps(as_file))
            reread = system_result_from_dict(as_file, f"{label}/{name}")
            for mode in ("median", "full", "reported"):
                ev = evaluate(gt, reread, mode)
                rows.append(_row(name, ev))
                figures[label][f"{name}/{mode}"] = ev.to_dict() | {
                    "kinematics_seconds": took,
                    "points": stats.n_points,
                    "points_above_horizon": stats.n_dropped_above_horizon,
                    "points_repeated_frame": stats.n_dropped_repeated_frame,
                }
            print(
                f"[{label}] {name}: {stats.n_points} points of {len(scorable.cars)} tracks in {took:.2f} s "
                f"({stats.n_dropped_above_horizon} above the horizon, "
                f"{stats.n_dropped_repeated_frame} repeated frames)",
                file=sys.stderr,
            )
        print(f"\n## {label} ({fname}, {args.recording})\n")
        print("\n".join(rows))
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
