"""Reading video files for offline analysis: decoding runs in its own thread (OpenCV releases
the GIL while decoding) so that it overlaps with the pipeline on a second core; `in_thread` does
the same for any other per-frame stage.  A frame's time is its container timestamp (`FrameClock`),
so that a recording with dropped frames or a variable frame rate is measured in true seconds."""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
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


@dataclass
class FrameClock:
    """Seconds of each decoded frame from its container timestamp (OpenCV's ``CAP_PROP_POS_MSEC``).

    A recording that dropped frames, or one of variable frame rate, has gaps the frame count does not
    show, and its container's rate is only an average: frame index / rate would put every frame after a
    gap at the wrong time and every speed after it off (by the average's error, a fifth for a 25 fps
    camera that lost one frame in five).  So the time is the timestamp, counted from the first frame's
    (``index / fps`` there).  Where the timestamp says the same as ``index / fps`` to a millisecond (a
    constant-rate file, its timestamps rounded to the container's time base) ``index / fps`` is kept,
    bit for bit; where it is missing (NaN, negative) or does not move forward, the frame is one nominal
    interval after the previous one.
    """

    fps: float
    _origin: float | None = field(default=None, init=False, repr=False)  # container seconds at t = 0
    _last: float | None = field(default=None, init=False, repr=False)

    def __call__(self, pos_msec: float, index: int) -> float:
        nominal = index / self.fps
        t = nominal
        if math.isfinite(pos_msec) and pos_msec >= 0.0:
            if self._origin is None:
                self._origin = pos_msec / 1000.0 - nominal
            stamped = pos_msec / 1000.0 - self._origin
            if abs(stamped - nominal) > 1e-3:
                t = stamped
        if self._last is not None and not t > self._last:
            t = self._last + 1.0 / self.fps
        self._last = t
        return t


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
    """(info, iterator of (frame_idx, t, frame, decode_ms, prepared)) with decoding in a background thread;
    ``t`` is the frame's time in seconds from the first frame's (`FrameClock`).

    `prepare(frame)`, when given, runs in that thread too, right after decoding (``prepared`` is its
    result, else None): per-frame work that needs no state of the consumer, e.g. a detector's downscaling.
    ``decode_ms`` counts decoding only.
    """
    cap, info = open_video(path)
    limit = max_frames if max_frames is not None else -1
    clock = FrameClock(info.fps)

    def read() -> Iterator[tuple[int, float, np.ndarray, float, Any]]:
        idx = 0
        try:
            while idx != limit:
                t0 = time.perf_counter()
                ok, frame = cap.read()
                if not ok:
                    break
                ms = (time.perf_counter() - t0) * 1e3
                t = clock(float(cap.get(cv2.CAP_PROP_POS_MSEC)), idx)
                yield idx, t, frame, ms, (prepare(frame) if prepare is not None else None)
                idx += 1
        finally:
            cap.release()

    return info, in_thread(read(), prefetch, name="decode")
