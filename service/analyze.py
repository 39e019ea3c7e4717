"""`crashcast analyze`: run the pipeline over one video file and write its results.

Outputs in the chosen folder: ``system.json`` (BrnoCompSpeed system-result format plus
``speed_kmh`` per car: the median of its measured frames' speeds from its sixth fix on one course, null
for a track that never had six), ``states.jsonl`` (one line a frame), ``alerts.jsonl`` (one line an alert or
incident update) and ``timing.json`` (frames, wall seconds, ms per stage, the video).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.annotate import annotate_frame
from service.calibration import Calibration
from service.detect.base import Detector
from service.output_folder import OutputPathError, output_folder
from service.pipeline import SETTLED_FIXES, STAGES, CameraPipeline, PipelineConfig
from service.types import Detection
from service.video import frames, in_thread

ProgressFn = Callable[[int, int], None]


def _annotated_writer(path: str | Path, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
    """An open MPEG-4 writer of frames ``size`` (width, height) at ``path``, or OutputPathError."""
    p = Path(path)
    output_folder(p.parent, f"the annotated video {p.name}")
    writer = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise OutputPathError(
            f"cannot write the annotated video {p}: OpenCV could not open it for writing "
            "(expected a writable path ending in .mp4, not a folder)"
        )
    return writer


@dataclass
class CarTrack:
    """A vehicle's history as BrnoCompSpeed's result format wants it."""

    cls: str
    frames: list[int] = field(default_factory=list)
    pos_x: list[float] = field(default_factory=list)
    pos_y: list[float] = field(default_factory=list)
    # the smoothed speed at each of ``frames`` at which the track had `SETTLED_FIXES` fixes on one course
    speeds_kmh: list[float] = field(default_factory=list)
    settled: bool = False  # the track reached `SETTLED_FIXES` fixes on one course in a measured frame

    def add(self, frame: int, contact_px: np.ndarray, speed_kmh: float, fixes: int) -> None:
        """A measured frame: its road-contact image point, and its speed if the track had ``fixes`` enough."""
        self.frames.append(frame)
        self.pos_x.append(float(contact_px[0]))
        self.pos_y.append(float(contact_px[1]))
        if fixes >= SETTLED_FIXES:
            self.speeds_kmh.append(speed_kmh)
            self.settled = True

    @property
    def speed_kmh(self) -> float | None:
        """The car's speed: the median of its measured frames' speeds once its track had `SETTLED_FIXES`
        fixes on one course; None for a track that never had them in a measured frame.

        Not the speed at its last appearance (the paper's): a car leaves the view far away or cut by
        the frame's edge, where the fixes are worst; the median is robust to those.  A young track's
        first speeds are the filter's first guesses (a far track's read 100-400 km/h) and are left
        out, not outvoted: a car seen for 10-30 frames has too few others for the median to outvote
        five guesses.  (On the development suite that took the speed per car against its true speed
        over the same frames from 1.731 / 0.818 to 1.714 / 0.796 km/h, mean / median, and steady cars'
        from 1.338 / 0.762 to 1.244 / 0.681.  Weighting the median by the filter's speed variance did
        worse: 2.067 / 0.789, the variance being overconfident on merged blobs' fixes.)
        """
        return float(np.median(self.speeds_kmh)) if self.settled and self.speeds_kmh else None


@dataclass
class AnalyzeSummary:
    frames: int
    wall_s: float
    fps: float
    vehicles: int
    alerts: int
    timing_ms: dict[str, float]


def analyze_video(
    video: str | Path,
    cal: Calibration,
    detector: Detector,
    out_dir: str | Path,
    config: PipelineConfig | None = None,
    annotated: str | Path | None = None,
    max_frames: int | None = None,
    progress: ProgressFn | None = None,
    *,
    overlap: bool = True,
) -> AnalyzeSummary:
    """Run the pipeline over `video` and write its outputs into `out_dir` (see the module's doc).

    With `overlap` (the default) three threads share the work: decoding (with the detector's
    `prepare`, its downscaling, when it has one), detection, and the rest of the pipeline, each a few
    frames ahead of the next.  The detector still sees every frame once, in order, so the outputs are
    those of the plain loop (``overlap=False``); the per-stage times in timing.json are then work per
    frame of stages that run side by side, and add up to more than the wall time per frame.
    """
    out = output_folder(out_dir)
    prepare = getattr(detector, "prepare", None) if overlap else None
    info, decoded = frames(video, max_frames, prepare=prepare if callable(prepare) else None)
    writer: cv2.VideoWriter | None = None
    if annotated is not None and info.width > 0 and info.height > 0:
        # Opened before any work: a path that cannot be written fails at once, not after the whole video.
        try:
            writer = _annotated_writer(annotated, info.fps, (info.width, info.height))
        except OutputPathError:
            decoded.close()
            raise
    total = info.frames if max_frames is None else min(max_frames, info.frames or max_frames)
    handed = _HandedDetections()
    pipeline = CameraPipeline(cal, handed if overlap else detector, config)
    stream = in_thread(_detected(detector, decoded), prefetch=4, name="detect") if overlap else decoded
    cars: dict[int, CarTrack] = {}
    stage_ms = dict.fromkeys(("decode", *STAGES, "write"), 0.0)
    n = n_alerts = 0
    t_start = time.perf_counter()
    with (
        closing(stream),  # on an error too: the decode and detect threads stop
        (out / "states.jsonl").open("w") as states_f,
        (out / "alerts.jsonl").open("w") as alerts_f,
    ):
        for item in stream:
            idx, t, frame, decode_ms = item[:4]
            stage_ms["decode"] += decode_ms
            if overlap:
                handed.hand(frame, item[4])
                stage_ms["detect"] += item[5]
            res = pipeline.process(frame, t, idx)
            for k, v in res.timing_ms.items():
                stage_ms[k] += v
            t0 = time.perf_counter()
            states_f.write(res.state.model_dump_json(by_alias=True, exclude_none=True) + "\n")
            for a in res.alerts:
                alerts_f.write(a.model_dump_json(exclude_none=True) + "\n")
            n_alerts += len(res.alerts)
            fixes = dict(zip(res.batch.ids.tolist(), res.batch.n_obs.tolist(), strict=True))
            for v in res.state.vehicles:
                rec = res.records.get(v.id)
                if rec is None or rec.contact_px is None or not rec.measured or rec.cut:
                    continue
                car = cars.setdefault(v.id, CarTrack(cls=v.cls))
                car.add(idx, rec.contact_px, v.speed_kmh, fixes.get(v.id, 0))
            if annotated is not None:
                if writer is None:  # (a container that did not give the frame size)
                    writer = _annotated_writer(annotated, info.fps, (frame.shape[1], frame.shape[0]))
                writer.write(annotate_frame(frame, cal, res, res.alerts))
            stage_ms["write"] += (time.perf_counter() - t0) * 1e3
            n += 1
            if progress is not None:
                progress(n, total)
    if writer is not None:
        writer.release()
    wall = time.perf_counter() - t_start
    system = {
        "camera_calibration": {
            "vp1": [float(v) for v in cal.vp1],
            "vp2": [float(v) for v in cal.vp2],
            "pp": [float(v) for v in cal.pp],
            "scale": cal.scale,
        },
        "cars": [
            {
                "id": cid,
                "class": c.cls,
                "frames": c.frames,
                "posX": c.pos_x,
                "posY": c.pos_y,
                "speed_kmh": c.speed_kmh,
            }
            for cid, c in sorted(cars.items())
            if len(c.frames) >= 2
        ],
    }
    (out / "system.json").write_text(json.dumps(system))
    per_frame = {k: (v / n if n else 0.0) for k, v in stage_ms.items()}
    summary = AnalyzeSummary(
        frames=n,
        wall_s=wall,
        fps=n / wall if wall > 0 else 0.0,
        vehicles=len(system["cars"]),
        alerts=n_alerts,
        timing_ms=per_frame,
    )
    timing = {
        "frames": n,
        "wall_s": wall,
        "fps": summary.fps,
        "video_fps": info.fps,
        "image_size": [info.width, info.height],
        # which video this is, so that `crashcast eval` can refuse to score it against another scene
        "video": {"name": Path(video).name, "bytes": _file_bytes(video)},
        "ms_per_frame": per_frame,
    }
    (out / "timing.json").write_text(json.dumps(timing, indent=1))
    return summary


def _file_bytes(video: str | Path) -> int | None:
    """Size of a video file, None for a stream (rtsp://, a device)."""
    try:
        return Path(video).stat().st_size
    except OSError:
        return None


class _HandedDetections:
    """Detector stand-in for `CameraPipeline`: returns the detections computed ahead for this very frame."""

    def __init__(self) -> None:
        self._frame: np.ndarray | None = None
        self._dets: list[Detection] = []

    def hand(self, frame: np.ndarray, dets: list[Detection]) -> None:
        self._frame, self._dets = frame, dets

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        if frame is not self._frame:
            raise RuntimeError("the pipeline asked for detections of a frame it was not handed")
        dets, self._frame, self._dets = self._dets, None, []
        return dets


def _detected(
    detector: Detector, decoded: Iterator[tuple[int, float, np.ndarray, float, Any]]
) -> Iterator[tuple[int, float, np.ndarray, float, list[Detection], float]]:
    """Decoded frames with their detections and the detector's ms (frames in order: its state follows)."""
    with closing(decoded):
        for idx, t, frame, decode_ms, prepared in decoded:
            t0 = time.perf_counter()
            dets = detector.detect(frame, t) if prepared is None else detector.detect(frame, t, prepared=prepared)
            yield idx, t, frame, decode_ms, dets, (time.perf_counter() - t0) * 1e3


def load_roi(value: str | None) -> list[list[float]] | None:
    """ROI from a JSON file path or an inline JSON list of [x, y] points."""
    if value is None:
        return None
    p = Path(value)
    text = p.read_text() if p.exists() else value
    try:
        pts = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"--roi must be a JSON list of [x, y] image points or a file holding one: {err.msg}") from None
    if isinstance(pts, dict):
        pts = pts.get("roi")
    arr = np.asarray(pts, dtype=np.float64) if isinstance(pts, list) else np.zeros((0,))
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3 or not np.all(np.isfinite(arr)):
        raise ValueError("--roi must be a polygon of at least 3 [x, y] image points")
    return arr.tolist()
