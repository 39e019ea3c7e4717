"""Reading video files for offline analysis: decoding runs in its own thread (OpenCV releases
the GIL while decoding) so that it overlaps with the pipeline on a second core; `in_thread` does
the same for any other per-frame stage."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

T = TypeVar("T")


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


_END = object()  # what a producer thread puts after its last item


def in_thread(items: Iterable[T], prefetch: int = 8, name: str = "prefetch") -> Iterator[T]:
    """Iterate `items` in a background thread, up to `prefetch` items ahead of the consumer.

    What the iterable does per item (decoding, detection: OpenCV and numpy release the GIL in their
    heavy calls) then overlaps with the consumer's own work on another core.  An exception raised while
    producing an item is raised to the consumer when it reaches that item; the producer stops soon after
    the consumer does (it ends, breaks or raises).
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
    stop = threading.Event()
    it = iter(items)

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in it:
                if not put((True, item)):
                    return
        except BaseException as err:  # handed over to the consumer, raised there
            put((False, err))
            return
        put(_END)

    thread = threading.Thread(target=produce, name=name, daemon=True)

    def consume() -> Iterator[T]:
        thread.start()
        try:
            while True:
                got = q.get()
                if got is _END:
                    return
                ok, item = got
                if not ok:
                    raise item
                yield item
        finally:
            stop.set()
            thread.join(timeout=5)
            if not thread.is_alive() and hasattr(it, "close"):
                it.close()  # e.g. a generator's own clean-up (an inner in_thread stops its producer)

    return consume()


def frames(
    path: str | Path,
    max_frames: int | None = None,
    prefetch: int = 8,
    prepare: Callable[[np.ndarray], Any] | None = None,
) -> tuple[VideoInfo, Iterator]:
    """(info, iterator of (frame_idx, t, frame, decode_ms, prepared)) with decoding in a background thread.

    `prepare(frame)`, when given, runs in that thread too, right after decoding (``prepared`` is its
    result, else None): per-frame work that needs no state of the consumer, e.g. a detector's downscaling.
    ``decode_ms`` counts decoding only.
    """
    cap, info = open_video(path)
    limit = max_frames if max_frames is not None else -1

    def read() -> Iterator[tuple[int, float, np.ndarray, float, Any]]:
        idx = 0
        try:
            while idx != limit:
                t0 = time.perf_counter()
                ok, frame = cap.read()
                if not ok:
                    break
                ms = (time.perf_counter() - t0) * 1e3
                yield idx, idx / info.fps, frame, ms, (prepare(frame) if prepare is not None else None)
                idx += 1
        finally:
            cap.release()

    return info, in_thread(read(), prefetch, name="decode")
