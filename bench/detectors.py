"""Detector cost (ms per frame) at 1080p, and accuracy against a rendered synthetic scene.

    python bench/detectors.py                       # toy 1080p scene: motion variants (+ YOLOX-Nano if present)
    python bench/detectors.py --scene-dir DIR       # DIR from `crashcast synth`: video.mp4 + truth.json,
                                                    # timing and recall/precision vs truth (IoU >= 0.5)
    python bench/detectors.py --threads 2 --frames 150 --model PATH.onnx
    python bench/detectors.py --real                # mean vehicles a frame on ../shared/data/videos

Only `detect()` is timed (rendering/decoding excluded).  Scored vehicles: fully visible, box area >=
--min-area px, and (``iso``) no other vehicle within 6 px; detections overlapping unscored vehicles are
neither hits nor false alarms.  Scoring starts at --score-from seconds (after warm-up and settling).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.detect.motion import MotionDetector  # noqa: E402
from service.detect.onnx_models import OnnxDetector, box_iou  # noqa: E402
from service.detect.toyscene import render_toy_scene  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
YOLOX = DATA / "models" / "yolox_nano.onnx"


def toy_frames(n: int) -> Iterator[tuple[np.ndarray, float, list[tuple[np.ndarray, bool]]]]:
    for frame, t, truths in render_toy_scene(1920, 1080, duration_s=n / 25.0, fps=25.0, seed=1):
        yield frame, t, [(tr.box, tr.fully_visible) for tr in truths]


def scene_frames(scene: Path, n: int | None) -> Iterator[tuple[np.ndarray, float, list[tuple[np.ndarray, bool]]]]:
    from service.synth import load_truth

    truth = load_truth(scene / "truth.json")
    per_frame: dict[int, list[tuple[np.ndarray, bool]]] = {}
    for v in truth.vehicles:
        for k, f in enumerate(v.frame):
            per_frame.setdefault(f, []).append((np.asarray(v.image_box[k], float), bool(v.fully_visible[k])))
    cap = cv2.VideoCapture(str(scene / "video.mp4"))
    f = 0
    while n is None or f < n:
        ok, frame = cap.read()
        if not ok:
            break
        yield frame, f / truth.fps, per_frame.get(f, [])
        f += 1
    cap.release()


class Tally:
    def __init__(self, min_area: float, isolated: bool) -> None:
        self.min_area, self.isolated = min_area, isolated
        self.tp = self.fn = self.fp = self.hits = 0
        self.err: list[np.ndarray] = []
        self.ms: list[float] = []
        self.cpu: list[float] = []  # process CPU seconds: what the call costs, whoever else shares the cores

    def add(self, dets: list, truths: list[tuple[np.ndarray, bool]]) -> None:
        tb = np.array([b for b, _ in truths], float).reshape(-1, 4)
        area = (tb[:, 2] - tb[:, 0]) * (tb[:, 3] - tb[:, 1])
        scored = np.array([v for _, v in truths], bool) & (area >= self.min_area)
        if self.isolated and len(tb):
            near = box_iou(tb + np.array([-6.0, -6.0, 6.0, 6.0]), tb) > 0
            np.fill_diagonal(near, False)
            scored &= ~near.any(axis=1)
        db = np.array([d.box for d in dets], float).reshape(-1, 4)
        iou = box_iou(db, tb) if len(db) and len(tb) else np.zeros((len(db), len(tb)))
        r, c = linear_sum_assignment(-iou) if iou.size else (np.zeros(0, int), np.zeros(0, int))
        good = iou[r, c] >= 0.5
        match = dict(zip(c[good].tolist(), r[good].tolist(), strict=True))
        for j in np.flatnonzero(scored):
            if j in match:
                self.tp += 1
                self.err.append(db[match[j]] - tb[j])
            else:
                self.fn += 1
        hit = set(match.values())
        for i in range(len(db)):
            if i in hit:
                self.hits += 1
            elif not np.any(iou[i, ~scored] > 0.1):
                self.fp += 1

    def line(self, name: str, skip: int) -> str:
        ms = np.array(self.ms[skip:]) * 1e3
        cpu = np.array(self.cpu[skip:]) * 1e3
        s = (
            f"{name:24s} wall {np.median(ms):6.2f} ms median {np.percentile(ms, 90):6.2f} p90"
            f" | cpu {cpu.mean():6.2f} ms/frame"
        )
        if self.tp + self.fn:
            err = np.abs(np.array(self.err)) if self.err else np.zeros((1, 4))
            s += (
                f" | recall {self.tp / (self.tp + self.fn):.4f} ({self.tp}/{self.tp + self.fn})"
                f" precision {self.hits / max(self.hits + self.fp, 1):.4f} (fp {self.fp})"
                f" | |box err| mean x1 y1 x2 y2 {np.round(err.mean(0), 2).tolist()} px"
            )
        return s


def real_counts(model: Path | None, threads: int, seconds: float = 8.0) -> None:
    """Mean vehicles a frame per real video: motion (after warm-up + settling) and the ONNX model."""
    videos = sorted((DATA / "videos").glob("*")) if (DATA / "videos").is_dir() else []
    if not videos:
        print(f"no real videos in {DATA / 'videos'}")
        return
    onnx = OnnxDetector(model, threads=threads) if model and model.exists() else None
    for video in videos:
        cap = cv2.VideoCapture(str(video))
        fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
        motion, m_counts, o_counts, ms = MotionDetector(), [], [], []
        for i in range(int(fps * seconds)):
            ok, frame = cap.read()
            if not ok:
                break
            size = f"{frame.shape[1]}x{frame.shape[0]}"
            c0 = time.process_time()
            dets = motion.detect(frame, i / fps)
            ms.append(time.process_time() - c0)
            if i / fps >= motion.warmup_s + 3.0:
                m_counts.append(len(dets))
                if onnx is not None and i % 5 == 0:
                    o_counts.append(len(onnx.detect(frame, i / fps)))
        cap.release()
        line = f"{video.name:28s} {size:9s} motion {np.mean(m_counts):5.2f} a frame"
        line += f" ({1e3 * np.mean(ms):.2f} ms cpu)"
        if o_counts:
            line += f" | {model.stem} {np.mean(o_counts):5.2f} a frame"
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene-dir", type=Path, help="rendered synthetic scene (video.mp4, truth.json)")
    ap.add_argument("--frames", type=int, default=200, help="frames to run (toy scene or first N of the video)")
    ap.add_argument("--threads", type=int, default=2, help="OpenCV / onnxruntime threads")
    ap.add_argument("--model", type=Path, default=YOLOX, help="ONNX model to time (skipped when absent)")
    ap.add_argument("--min-area", type=float, default=1000.0, help="scored vehicles: box area >= this (px)")
    ap.add_argument("--all", action="store_true", help="score every fully visible vehicle, not only isolated ones")
    ap.add_argument("--score-from", type=float, default=4.5, help="seconds before scoring starts")
    ap.add_argument("--real", action="store_true", help="vehicle counts on the real videos in ../shared/data")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    if args.real:
        real_counts(args.model, args.threads)
        return
    detectors: dict[str, object] = {
        "motion (640, default)": MotionDetector(),
        "motion (640, raw pixel outlines)": MotionDetector(smooth_px=0),
        "motion (640, refine)": MotionDetector(refine=True),
        "motion (960)": MotionDetector(work_width=960),
        "motion (480)": MotionDetector(work_width=480),
    }
    if args.model and args.model.exists():
        detectors["onnx " + args.model.stem] = OnnxDetector(args.model, threads=args.threads)
    tallies = {k: Tally(args.min_area, not args.all) for k in detectors}
    frames = scene_frames(args.scene_dir, args.frames) if args.scene_dir else toy_frames(args.frames)
    n = 0
    shape = None
    for frame, t, truths in frames:
        shape = frame.shape
        for name, det in detectors.items():
            c0, t0 = time.process_time(), time.perf_counter()
            dets = det.detect(frame, t)  # type: ignore[attr-defined]
            tallies[name].ms.append(time.perf_counter() - t0)
            tallies[name].cpu.append(time.process_time() - c0)
            if t >= args.score_from:
                tallies[name].add(dets, truths)
        n += 1
    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    print(f"{n} frames {shape[1]}x{shape[0]}, {args.threads} threads, load {load}, source {args.scene_dir or 'toy'}")
    for name, tally in tallies.items():
        print(tally.line(name, skip=min(60, n // 2)))


if __name__ == "__main__":
    main()
