"""Reading video files for offline analysis: decoding runs in its own thread (OpenCV releases
the GIL while decoding) so that it overlaps with the pipeline on a second core."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


class VideoError(ValueError):
    """A video that cannot be opened or decoded; the message says which and why."""


@dataclass(frozen=True)
class VideoInfo:
    path: str
    width: int
    height: int
    fps: float
    frames: int  # as the container reports it; may be approximate


def open_video(path: str | Path) -> tuple[cv2.VideoCapture, VideoInfo]:
    p = Path(path)
    if not p.exists():
        raise VideoError(f"video file {p} does not exist")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise VideoError(f"cannot open {p} as a video (unsupported container or codec?)")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    info = VideoInfo(
        path=str(p),
        width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        fps=fps if fps > 0 else 25.0,
        frames=int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
    )
    return cap, info


def frames(path: str | Path, max_frames: int | None = None, prefetch: int = 8) -> tuple[VideoInfo, Iterator]:
    """(info, iterator of (frame_idx, t, frame, decode_ms)) with decoding in a background thread."""
    cap, info = open_video(path)
    q: queue.Queue = queue.Queue(maxsize=prefetch)
    stop = threading.Event()
    limit = max_frames if max_frames is not None else -1

    def reader() -> None:
        idx = 0
        try:
            while not stop.is_set() and idx != limit:
                t0 = time.perf_counter()
                ok, frame = cap.read()
                if not ok:
                    break
                item = (idx, idx / info.fps, frame, (time.perf_counter() - t0) * 1e3)
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                idx += 1
        finally:
            cap.release()
            q.put(None)

    thread = threading.Thread(target=reader, name="decode", daemon=True)
    thread.start()

    def iterate() -> Iterator[tuple[int, float, np.ndarray, float]]:
        try:
            while True:
                item = q.get()
                if item is None:
                    return
                yield item
        finally:
            stop.set()
            thread.join(timeout=5)

    return info, iterate()
