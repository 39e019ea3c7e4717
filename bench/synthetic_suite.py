"""The issue-3 accuracy figures on the synthetic suite, end to end with the real CLI:

    python bench/synthetic_suite.py --root /tmp/crashcast-suite [--jobs 2] [--detector motion]
    python bench/synthetic_suite.py --root /tmp/crashcast-holdout --holdout

1. `crashcast synth-suite --out ROOT/truth` (skipped when already rendered),
2. `crashcast analyze` on every scene's video with its noisy-lines calibration (what a user
   would measure on site, not the exact one), into ROOT/analyze/<scene>,
3. `crashcast eval ROOT/truth ROOT/analyze`, printing the paper's tables and crash figures.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def run(cmd: list[str]) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stdout + res.stderr)
        raise SystemExit(f"failed: {' '.join(cmd)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("/tmp/crashcast-suite"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--detector", default="motion")
    ap.add_argument("--model", default=None)
    ap.add_argument("--exact", action="store_true", help="use the exact calibration instead of the noisy lines")
    ap.add_argument("--annotated", action="store_true", help="also write annotated videos")
    ap.add_argument("--detector-option", action="append", default=[], help="KEY=VALUE passed to analyze")
    ap.add_argument(
        "--holdout",
        action="store_true",
        help="render the held-out suite (cameras and seeds never used to tune crashcast) when ROOT has none",
    )
    args = ap.parse_args()
    exe = [sys.executable, "-m", "crashcast"]
    truth = args.root / "truth"
    t0 = time.perf_counter()
    if not any(truth.glob("*/truth.json")):
        print(f"rendering the suite into {truth} ...", flush=True)
        run([*exe, "synth-suite", "--out", str(truth), *(["--holdout"] if args.holdout else [])])
    scenes = sorted(p for p in truth.iterdir() if (p / "truth.json").exists())
    print(f"{len(scenes)} scenes ({time.perf_counter() - t0:.0f} s); analysing with {args.jobs} jobs ...", flush=True)

    def analyse(scene: Path) -> None:
        out = args.root / "analyze" / scene.name
        cal = scene / ("calibration.json" if args.exact else "lines.json")
        cmd = [
            *exe,
            "analyze",
            str(scene / "video.mp4"),
            "-c",
            str(cal),
            "-o",
            str(out),
            "-q",
            "--detector",
            args.detector,
        ]
        if args.model:
            cmd += ["--model", args.model]
        for opt in args.detector_option:
            cmd += ["--detector-option", opt]
        if args.annotated:
            cmd += ["--annotated", str(out / "annotated.mp4")]
        run(cmd)
        print(f"  analysed {scene.name}", flush=True)

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(analyse, scenes))
    res = subprocess.run([*exe, "eval", str(truth), str(args.root / "analyze")], capture_output=True, text=True)
    (args.root / "analyze" / "eval.md").write_text(res.stdout)
    sys.stdout.write(res.stdout)
    sys.stderr.write(res.stderr)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s; full summary in {args.root / 'analyze' / 'eval.json'}")


if __name__ == "__main__":
    main()
