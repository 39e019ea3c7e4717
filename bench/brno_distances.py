"""Real distances on BrnoCompSpeed: the paper's Table 1 from the dataset's measured segments.

(a) every published calibration (``reference_calibrations_extracted.json``: 15 recordings x
    5 systems) measures every ``distanceMeasurement`` segment of its recording;
(b) crashcast calibrates from the measured segments themselves (toVP1 -> lines_u, others ->
    lines_v), one segment as the reference length, the rest measured, leave-one-out over the
    reference; principal point the image centre (960, 540) and, separately, Brno's (960.5, 540.5).

Also checks that ``service.geometry`` measures exactly what BrnoCompSpeed's own projection
(``code/loading.py``) measures with the same calibration.

    python bench/brno_distances.py [--data ../shared/data/brnocompspeed] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from service.brno import brno_plane_points, load_ground_truth
from service.brno.distances import (
    PAPER_TABLE1,
    DistanceTable,
    SegmentErrors,
    leave_one_out,
    measure_with_calibration,
)
from service.calibration import Calibration, CalibrationError

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "brnocompspeed"
LABELS = {
    "dubska_bmvc14": "FullACC",
    "dubska_optimal_scale": "OptScale",
    "dubska_optimal_scale_vp2": "OptScaleVP2",
    "dubska_optimal_calib": "OptCalib",
    "dubska_optimal_calib_vp2": "OptCalibVP2",
}
HEADER = (
    "| {first} | n along | mean abs [m] | median abs [m] | mean rel [%] | median rel [%] "
    "| n across | mean abs [m] | median abs [m] | mean rel [%] | median rel [%] |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|"
)


def _row(name: str, t: DistanceTable) -> str:
    def cells(g) -> str:  # noqa: ANN001
        return f"{g.n} | {g.mean_abs_m:.4f} | {g.median_abs_m:.4f} | {g.mean_rel_pct:.2f} | {g.median_rel_pct:.2f}"

    return f"| {name} | {cells(t.along)} | {cells(t.across)} |"


def _paper_row() -> str:
    a, c = PAPER_TABLE1["along"], PAPER_TABLE1["across"]
    return (
        f"| paper (Yu et al. 2018) | - | {a['mean_abs_m']:.4f} | {a['median_abs_m']:.4f} | {a['mean_rel_pct']:.2f} "
        f"| {a['median_rel_pct']:.2f} | - | {c['mean_abs_m']:.4f} | {c['median_abs_m']:.4f} | "
        f"{c['mean_rel_pct']:.2f} | {c['median_rel_pct']:.2f} |"
    )


def published(data: Path) -> tuple[str, dict, float]:
    refs = json.loads((data / "reference_calibrations_extracted.json").read_text())
    per_system: dict[str, list[SegmentErrors]] = {}
    per_recording: dict[str, dict[str, dict]] = {}
    worst_convention = 0.0
    for rec, systems in refs.items():
        gt = load_ground_truth(data / rec / "gt_data.pkl")
        per_recording[rec] = {}
        for system, entry in systems.items():
            cc = entry["camera_calibration"]
            cal = Calibration(np.array(cc["vp1"]), np.array(cc["vp2"]), np.array(cc["pp"]), float(cc["scale"]))
            err = measure_with_calibration(gt, cal)
            per_system.setdefault(system, []).append(err)
            per_recording[rec][system] = DistanceTable.of(err).to_dict()
            # BrnoCompSpeed's own projection of the same segments (plane n·X + 10 = 0).
            pairs = gt.distance_pairs
            brno = cal.scale * np.linalg.norm(
                brno_plane_points(cal, pairs[:, :2]) - brno_plane_points(cal, pairs[:, 2:]), axis=1
            )
            worst_convention = max(worst_convention, float(np.max(np.abs(err.measured_m - brno) / brno)))
    lines = [HEADER.format(first="calibration system")]
    out: dict = {"per_recording": per_recording, "per_system": {}}
    for system, parts in per_system.items():
        t = DistanceTable.of(SegmentErrors.concat(parts))
        out["per_system"][system] = t.to_dict()
        lines.append(_row(f"{LABELS.get(system, system)} ({len(parts)} rec.)", t))
    total = DistanceTable.of(SegmentErrors.concat([p for parts in per_system.values() for p in parts]))
    out["overall"] = total.to_dict()
    lines.append(_row("all systems", total))
    lines.append(_paper_row())
    return "\n".join(lines), out, worst_convention


def self_calibrated(data: Path, pp: tuple[float, float]) -> tuple[str, dict]:
    lines = [HEADER.format(first="recording")]
    parts: list[SegmentErrors] = []
    ref_flags: list[np.ndarray] = []
    out: dict = {"pp": list(pp), "per_recording": {}, "skipped": {}}
    for rec_dir in sorted(p for p in data.iterdir() if (p / "gt_data.pkl").exists()):
        gt = load_ground_truth(rec_dir / "gt_data.pkl")
        try:
            cal, err, ref_along = leave_one_out(gt, np.array(pp))
        except CalibrationError as exc:
            out["skipped"][rec_dir.name] = str(exc)
            continue
        parts.append(err)
        ref_flags.append(ref_along)
        t = DistanceTable.of(err)
        out["per_recording"][rec_dir.name] = t.to_dict() | {"focal": cal.focal}
        lines.append(_row(rec_dir.name, t))
    total = DistanceTable.of(SegmentErrors.concat(parts))
    out["overall"] = total.to_dict()
    lines.append(_row(f"all ({len(parts)} rec.)", total))
    everything = SegmentErrors.concat(parts)
    ref = np.concatenate(ref_flags) if ref_flags else np.empty(0, dtype=bool)
    for name, mask in (("reference along", ref), ("reference across", ~ref)):
        t = DistanceTable.of(everything.subset(mask))
        out[f"overall_{name.replace(' ', '_')}"] = t.to_dict()
        lines.append(_row(f"all, {name} the road", t))
    lines.append(_paper_row())
    if out["skipped"]:
        lines.append("")
        lines.extend(f"skipped {rec}: {why}" for rec, why in out["skipped"].items())
    return "\n".join(lines), out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the brnocompspeed folder")
    ap.add_argument("--json", type=Path, default=None, help="also write all figures to this JSON file")
    args = ap.parse_args(argv)
    if not (args.data / "reference_calibrations_extracted.json").exists():
        print(f"error: {args.data} has no reference_calibrations_extracted.json (BrnoCompSpeed data)", file=sys.stderr)
        return 2
    table_a, out_a, worst = published(args.data)
    print("## (a) Published calibrations, measured segments of each recording\n")
    print(table_a)
    print(
        f"\nservice.geometry vs BrnoCompSpeed's own projection (code/loading.py), same calibrations: "
        f"largest relative difference {worst:.2e}"
    )
    results = {"published": out_a, "convention_max_rel_diff": worst}
    for label, pp in (("image centre", (960.0, 540.0)), ("Brno's pp", (960.5, 540.5))):
        table_b, out_b = self_calibrated(args.data, pp)
        print(f"\n## (b) Calibrated from the measured segments, leave-one-out reference, pp = {label} {pp}\n")
        print(table_b)
        results[f"self_calibrated_pp_{pp[0]}_{pp[1]}"] = out_b
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
