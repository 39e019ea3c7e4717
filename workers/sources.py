"""Frame sources: video files, RTSP and HTTP streams, each read by its own thread.

A source hands the consumer (the camera's processing loop) one frame at a time through a
one-frame slot:

- live streams (RTSP/HTTP) and files played in real time behave like a camera: the reader
  grabs continuously and keeps only the newest frame, so a slow consumer never works on a
  backlog; every frame replaced before it was taken is dropped and counted;
- files played as fast as possible hand over every frame (the reader waits for the consumer).

Timestamps stay true: an RTSP frame carries the stream's own (RTP) timestamp on the wall clock's
scale (`StreamClock`), anchored on the first live frame of the connection: OpenCV first hands over
the frames it buffered while opening, about 0.85 s of them within 13 ms, which are dropped (stale;
their grab times would bunch them, a car 1 m on in 0.5 ms: thousands of km/h, and a clock anchored
on the first of them would run 0.85 s ahead of the wall clock).
Other live frames (HTTP MJPEG has no timestamps of its own) carry the wall-clock time they were
grabbed; those that may begin or continue a burst wait half a frame interval in the slot for a newer
one (`BurstGate`), so frames that came together are not handed over a millisecond apart.  Both are
kept non-decreasing should the system clock be set back.  A file frame carries
its media time (`service.video.FrameClock`; it keeps increasing across loops), and a file played
in real time hands each frame over at that time.

Connections are re-opened with capped exponential back-off and jitter.  A stream that stops
sending without disconnecting is caught by OpenCV's read timeout (``stall_timeout_s``) and
re-opened; a read that hangs past even that is abandoned by a watchdog and a fresh reader
started, so one broken camera can never wedge its worker.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal
from urllib.parse import urlparse

import cv2
import numpy as np

from service.video import FrameClock
from workers.backoff import Backoff

log = logging.getLogger(__name__)

SourceKind = Literal["file", "rtsp", "http"]
SourceState = Literal["starting", "connecting", "online", "reconnecting", "stalled", "ended", "stopped", "error"]

# An RTSP connection's opening burst of buffered frames is dropped for at most this long: a stream whose
# reads never wait (one served faster than real time) is taken as it comes after that.
OPENING_BURST_MAX_S = 3.0
_STREAM_SCHEMES = {"rtsp": "rtsp", "rtsps": "rtsp", "rtmp": "rtsp", "http": "http", "https": "http"}
# OPENCV_FFMPEG_CAPTURE_OPTIONS is read by OpenCV at each open; setting it for one RTSP open must
# not race another camera's open in the same process.
_ENV_LOCK = threading.Lock()


class SourceError(ValueError):
    """A source URL or option that cannot work; the message says what was expected."""


@dataclass(frozen=True)
class Frame:
    image: np.ndarray
    index: int  # frame number: media frame index for files (continues across loops), capture count for live
    t: float  # seconds: media time for files, wall-clock capture time (unix) for live sources
    captured_at: float  # unix time the reader got the frame (frame age is measured from here)
    segment: int = 0  # bumped where the pictures jump (a looping file restarts): state must not carry over


@dataclass(frozen=True)
class SourceOptions:
    realtime: bool = True  # files: play at the file's frame rate (like a live camera) or as fast as possible
    loop: bool = False  # files: start again at the end (media time keeps increasing)
    open_timeout_s: float = 5.0
    stall_timeout_s: float = 5.0  # no frame for this long on an open stream: reconnect
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    backoff_jitter: float = 0.5
    default_fps: float = 25.0  # nominal rate of files and streams whose container does not say
    decode_threads: int = 0  # FFmpeg decoder threads; 0 = library default (1 is kinder on small machines)
    rtsp_transport: str = "tcp"  # interleaved TCP survives NAT and packet loss better than UDP

    def __post_init__(self) -> None:
        for name in ("open_timeout_s", "stall_timeout_s", "default_fps"):
            if not getattr(self, name) > 0:
                raise SourceError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.decode_threads < 0:
            raise SourceError(f"decode_threads must be >= 0, got {self.decode_threads}")
        if self.rtsp_transport not in ("tcp", "udp", ""):
            raise SourceError(
                f"rtsp_transport must be 'tcp', 'udp' or '' (FFmpeg default), got {self.rtsp_transport!r}"
            )


@dataclass(frozen=True)
class SourceStatus:
    kind: SourceKind
    url: str
    state: SourceState
    fps: float  # frames captured per second over the last few seconds
    frames_captured: int
    frames_delivered: int
    dropped: int  # replaced in the slot before the consumer took them
    reconnects: int  # successful re-opens after a loss
    failed_opens: int
    stalls: int  # times the stream went silent without disconnecting
    last_frame_time: float | None  # unix time of the last captured frame
    last_error: str | None
    media_fps: float | None  # files: the container's frame rate


@dataclass
class StreamClock:
    """Live frames' times from the stream's own timestamps, on the wall clock's scale.

    The first frame of a connection handed to it (the first live one: `VideoSource` drops the opening
    burst) is stamped with its grab time; each later one with that plus how far its stream timestamp
    moved on.  A frame whose timestamp is missing or does not move
    forward (the first frames of a connection may all say 0) comes one nominal interval after the
    last, or at its grab time if that is later: frames handed over together are never bunched.
    Should the stream's time drift from the grab times by more than ``max_skew_s`` (a camera clock
    running off, a jump in the stream), or put a frame within a quarter interval of the last, the
    clock re-anchors there, never going back.
    """

    max_skew_s: float = 10.0
    _interval: float = field(default=0.04, init=False, repr=False)  # the stream's nominal frame interval, s
    _offset: float | None = field(default=None, init=False, repr=False)  # wall s minus stream s
    _last_pts: float | None = field(default=None, init=False, repr=False)

    def reset(self, fps: float) -> None:
        """A new connection at nominally ``fps`` (> 0) frames a second: its timestamps start afresh."""
        self._interval = 1.0 / fps
        self._offset = self._last_pts = None

    def __call__(self, pos_msec: float, grabbed: float, last_t: float) -> float:
        """The frame's time, from its stream timestamp ``pos_msec`` (OpenCV's CAP_PROP_POS_MSEC), its grab
        time ``grabbed`` and the last frame's time ``last_t`` (0 before the first)."""
        later = max(grabbed, last_t + self._interval) if last_t > 0.0 else grabbed
        pts = pos_msec / 1000.0
        if not (math.isfinite(pts) and pts >= 0.0) or (self._last_pts is not None and pts <= self._last_pts):
            return later
        self._last_pts = pts
        if self._offset is not None:
            t = self._offset + pts
            # (closer to the last frame than a quarter interval: the stamps and the clock disagree, re-anchor)
            if t >= last_t + 0.25 * self._interval and abs(t - grabbed) <= self.max_skew_s:
                return t
        self._offset = later - pts
        return later


@dataclass
class BurstGate:
    """How long a live frame without timestamps of its own waits in the slot before it may be taken.

    Frames that come together (after a reconnect, or a network hiccup) were sent over a longer time
    than they took to arrive, and grab times would bunch them.  So a frame that may begin or continue
    such a burst waits half a frame interval, for a newer one to replace it: the first frame of a
    connection, one that came after a pause of over 1.5 intervals, and one that came within a quarter
    interval of the last.  A frame at the camera's own pace is handed over at once.  The interval is
    learnt from the gaps between frames (those between a quarter and four intervals), starting from
    the nominal rate, so a camera slower or faster than its stream says is followed.
    """

    _interval: float = field(default=0.04, init=False, repr=False)  # s
    _last_grab: float | None = field(default=None, init=False, repr=False)

    def reset(self, fps: float) -> None:
        """A new connection at nominally ``fps`` (> 0) frames a second."""
        self._interval = 1.0 / fps
        self._last_grab = None

    def hold_s(self, grabbed: float) -> float:
        """How long the frame grabbed at ``grabbed`` (monotonic s) waits in the slot."""
        last, self._last_grab = self._last_grab, grabbed
        if last is None:
            return 0.5 * self._interval
        gap, interval = grabbed - last, self._interval
        if 0.25 * interval <= gap <= 4.0 * interval:  # a frame interval, not a burst or an outage: learn it
            self._interval += 0.1 * (gap - interval)
        return 0.5 * interval if gap < 0.25 * interval or gap > 1.5 * interval else 0.0


def parse_source(url: str) -> tuple[SourceKind, str]:
    """Classify a source string: ``rtsp://``/``rtsps://``, ``http(s)://``, ``file://PATH`` or a plain path."""
    if not isinstance(url, str) or not url.strip():
        raise SourceError("source must be a non-empty string: a file path, file://PATH, rtsp://... or http(s)://...")
    url = url.strip()
    parsed = urlparse(url)
    scheme = parsed.scheme.lower()
    if scheme in _STREAM_SCHEMES:
        if not parsed.netloc:
            raise SourceError(f"source {url!r} has no host; expected e.g. rtsp://HOST:554/PATH")
        return _STREAM_SCHEMES[scheme], url
    if scheme == "file":
        return "file", parsed.path
    if scheme and len(scheme) > 1:  # one letter is a Windows drive, not a scheme
        raise SourceError(
            f"unsupported source scheme {scheme!r} in {url!r}; expected a file path, rtsp:// or http(s)://"
        )
    return "file", url


def open_capture(
    url: str, open_timeout_s: float, read_timeout_s: float, decode_threads: int = 0, rtsp_transport: str = ""
) -> cv2.VideoCapture:
    """Open ``url`` with OpenCV's FFmpeg back-end, with open and per-read timeouts."""
    params = [
        cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
        max(1, round(open_timeout_s * 1000)),
        cv2.CAP_PROP_READ_TIMEOUT_MSEC,
        max(1, round(read_timeout_s * 1000)),
    ]
    if decode_threads:
        params += [cv2.CAP_PROP_N_THREADS, decode_threads]
    env_key = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
    if rtsp_transport and env_key not in os.environ:
        with _ENV_LOCK:
            os.environ[env_key] = f"rtsp_transport;{rtsp_transport}"
            try:
                return cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)
            finally:
                os.environ.pop(env_key, None)
    return cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)


class VideoSource:
    """One camera's frames, read by a background thread; see the module docstring."""

    def __init__(self, url: str, options: SourceOptions | None = None, *, rng: random.Random | None = None) -> None:
        self.kind, self.target = parse_source(url)
        self.url = url
        self.options = options or SourceOptions()
        self._rng = rng or random.Random()
        self.live = self.kind != "file"
        # Only a file played as fast as possible hands over every frame; everything else is a "camera".
        self._lossless = self.kind == "file" and not self.options.realtime
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._slot: Frame | None = None
        self._gen = 0
        self._thread: threading.Thread | None = None
        self._op_started: float | None = None  # monotonic start of the reader's current blocking call
        self._state: SourceState = "starting"
        self._last_error: str | None = None
        self._captured = 0
        self._delivered = 0
        self._dropped = 0
        self._reconnects = 0
        self._failed_opens = 0
        self._stalls = 0
        self._abandoned = 0
        self._times: deque[float] = deque(maxlen=64)
        self._last_frame_time: float | None = None
        self._media_fps: float | None = None
        self._media_index = 0  # file frames handed out so far (continues across loops)
        self._media_clock: FrameClock | None = None  # file frames' times from their timestamps
        self._segment = 0  # loops of a file so far
        # Live timestamps: wall-clock time, but never decreasing (the pipeline's kinematics need
        # that), so it runs on the monotonic clock anchored to the wall clock and follows the wall
        # clock only when that jumps forward.
        self._anchor = time.time() - time.monotonic()
        self._last_t = 0.0
        self._stream_clock = StreamClock() if self.kind == "rtsp" else None
        self._burst_gate = BurstGate() if self.kind == "http" else None
        self._slot_ready = 0.0  # monotonic time from which the slot's frame may be taken
        self._last_stamp = 0.0  # the last live frame's t
        self._pass_frames = 0  # frames read since the current capture was opened

    # ---- consumer side -------------------------------------------------------------------

    def start(self) -> VideoSource:
        if self._thread is not None:
            raise RuntimeError("source already started")
        self._spawn_reader()
        return self

    def read(self, timeout: float | None = None) -> Frame | None:
        """The newest frame not yet taken, waiting up to ``timeout`` s; None on timeout, end or stop."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._slot is None or time.monotonic() < self._slot_ready:
                if self._stop.is_set() or (self._slot is None and self._state == "ended"):
                    return None
                now = time.monotonic()
                remaining = 0.5 if deadline is None else deadline - now
                if remaining <= 0:
                    return None
                wait = min(remaining, 0.5) if self._slot is None else min(remaining, self._slot_ready - now)
                self._cond.wait(max(wait, 0.0))
                self._watchdog()
            frame, self._slot = self._slot, None
            self._delivered += 1
            self._cond.notify_all()
            return frame

    @property
    def ended(self) -> bool:
        """A file played to its end (and not looping) whose last frame has been taken."""
        with self._cond:
            return self._state == "ended" and self._slot is None

    def request_stop(self) -> None:
        """Ask the reader to stop without waiting for it (stopping many cameras at once)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    def stop(self, timeout: float = 5.0) -> None:
        self.request_stop()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
        with self._cond:
            if self._state != "ended":
                self._state = "stopped"

    def __enter__(self) -> VideoSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def status(self) -> SourceStatus:
        with self._cond:
            self._watchdog()
            now = time.time()
            state = self._state
            if (
                state == "online"
                and self._last_frame_time is not None
                and now - self._last_frame_time > self.options.stall_timeout_s
            ):
                state = "stalled"  # the read has not timed out yet, but the camera is silent
            fps = 0.0
            span = self._times[-1] - self._times[0] if len(self._times) >= 2 else 0.0
            if span > 0:
                interval = span / (len(self._times) - 1)
                # A silent source reads 0 fps rather than its rate from before it went quiet.
                fps = 1.0 / interval if now - self._times[-1] < max(2.0, 3.0 * interval) else 0.0
            return SourceStatus(
                kind=self.kind,
                url=self.url,
                state=state,
                fps=fps,
                frames_captured=self._captured,
                frames_delivered=self._delivered,
                dropped=self._dropped,
                reconnects=self._reconnects,
                failed_opens=self._failed_opens,
                stalls=self._stalls,
                last_frame_time=self._last_frame_time,
                last_error=self._last_error,
                media_fps=self._media_fps,
            )

    # ---- reader side ---------------------------------------------------------------------

    def _spawn_reader(self) -> None:
        gen = self._gen
        self._thread = threading.Thread(target=self._run, args=(gen,), name=f"source-{self.kind}-{gen}", daemon=True)
        self._thread.start()

    def _watchdog(self) -> None:
        """Abandon a reader stuck in one call far past its timeouts (called with the lock held)."""
        started = self._op_started
        limit = self.options.open_timeout_s + self.options.stall_timeout_s + 2.0
        if started is None or self._stop.is_set() or time.monotonic() - started < limit:
            return
        log.warning("%s: reader stuck for %.1f s in one call; starting a fresh one", self.url, limit)
        self._abandoned += 1
        self._stalls += 1
        self._gen += 1
        self._op_started = None
        self._state = "stalled"
        self._spawn_reader()

    def _current(self, gen: int) -> bool:
        return gen == self._gen and not self._stop.is_set()

    def _set(self, gen: int, state: SourceState, error: str | None = None) -> None:
        with self._cond:
            if gen == self._gen and self._state not in ("stopped",):
                self._state = state
                if error is not None:
                    self._last_error = error
                self._cond.notify_all()

    def _open(self, gen: int) -> cv2.VideoCapture | None:
        opts = self.options
        if self.kind == "file" and not Path(self.target).is_file():
            self._last_error = f"video file {self.target!r} does not exist or is not a file"
            return None
        self._op_started = time.monotonic()
        try:
            cap = open_capture(
                self.target,
                opts.open_timeout_s,
                opts.stall_timeout_s,
                opts.decode_threads,
                opts.rtsp_transport if self.kind == "rtsp" else "",
            )
        finally:
            if gen == self._gen:
                self._op_started = None
        if not cap.isOpened():
            cap.release()
            what = "video file" if self.kind == "file" else f"{self.kind} stream"
            self._last_error = f"cannot open {what} {self.url!r}"
            return None
        return cap

    def _run(self, gen: int) -> None:
        opts = self.options
        backoff = Backoff(opts.backoff_initial_s, opts.backoff_max_s, 2.0, opts.backoff_jitter, self._rng)
        connected_before = self._captured > 0 or gen > 0
        while self._current(gen):
            self._set(gen, "reconnecting" if connected_before else "connecting")
            cap = self._open(gen)
            if not self._current(gen):
                if cap is not None:
                    cap.release()
                break
            if cap is None:
                self._failed_opens += 1
                self._set(gen, "error" if self.kind == "file" else "reconnecting", self._last_error)
                log.info("%s: %s; retrying", self.url, self._last_error)
                if backoff.sleep(self._stop):
                    break
                continue
            if connected_before:
                self._reconnects += 1
            connected_before = True
            try:
                outcome = self._pump(cap, gen, backoff)
            finally:
                cap.release()
            if outcome in ("stop", "abandoned"):
                break
            if self.kind == "file":
                if outcome == "eof" and opts.loop:
                    self._segment += 1
                    if self._pass_frames == 0:  # an empty or unreadable file: do not spin
                        self._failed_opens += 1
                        self._set(gen, "error", f"video file {self.target!r} has no readable frames")
                        if backoff.sleep(self._stop):
                            break
                    continue
                self._set(gen, "ended")
                break
            if outcome == "stalled":
                self._stalls += 1
                self._set(gen, "stalled", f"no frame for {opts.stall_timeout_s:g} s; reconnecting")
            else:
                self._set(gen, "reconnecting", "stream ended or disconnected; reconnecting")
            log.info("%s: %s", self.url, self._last_error)
            if backoff.sleep(self._stop):
                break
        with self._cond:
            self._cond.notify_all()

    def _pump(self, cap: cv2.VideoCapture, gen: int, backoff: Backoff) -> str:
        """Read frames from an open capture until it fails; return why it stopped."""
        opts = self.options
        self._pass_frames = 0
        # The stream's nominal rate, where it says one (a file's container, an RTSP stream's SDP).
        nominal = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        nominal = nominal if math.isfinite(nominal) and 0.0 < nominal < 1000.0 else opts.default_fps
        media_clock: FrameClock | None = None  # files only
        pass_ms = 0.0
        if self.kind == "file":
            self._media_fps = nominal
            if self._media_clock is None or self._media_clock.fps != nominal:
                self._media_clock = FrameClock(nominal)
            media_clock = self._media_clock
            # Each pass (a loop, a re-open) starts where the last ended on the source's one timeline.
            pass_ms = self._media_index * 1000.0 / nominal
        if self._stream_clock is not None:
            self._stream_clock.reset(nominal)
        if self._burst_gate is not None:
            self._burst_gate.reset(nominal)
        pace: tuple[float, float] | None = None  # (monotonic s, media s) of the pass's pacing anchor
        last_ok = time.monotonic()
        # An RTSP connection opens with the frames OpenCV buffered while probing the stream (about 0.85 s of
        # them, read back within milliseconds): stale, and the stream clock anchored on the first of them
        # would run that far ahead of the wall clock.  They are dropped until a read waits for its frame.
        opening_until = last_ok + OPENING_BURST_MAX_S if self.kind == "rtsp" else -math.inf
        while self._current(gen):
            self._op_started = started = time.monotonic()  # (the watchdog may clear the attribute)
            ok, image = cap.read()
            read_s = time.monotonic() - started
            if gen != self._gen:
                return "abandoned"
            self._op_started = None
            if self._stop.is_set():
                return "stop"
            if not ok or image is None:
                if self.kind == "file":
                    return "eof"
                silent = time.monotonic() - last_ok
                return "stalled" if silent >= 0.8 * opts.stall_timeout_s else "lost"
            last_ok = time.monotonic()
            self._pass_frames += 1
            backoff.reset()
            if media_clock is not None:
                pos = float(cap.get(cv2.CAP_PROP_POS_MSEC))  # (a missing stamp, NaN or negative, stays one)
                t = media_clock(pos + pass_ms if pos >= 0.0 else pos, self._media_index)
                if opts.realtime:
                    # Played like a camera: each frame handed over at its media time (a dropped-frame
                    # gap or a variable rate plays as recorded), from the pass's first frame on.
                    pace = pace or (time.monotonic(), t)
                    lag = time.monotonic() - (pace[0] + t - pace[1])
                    if lag < 0 and self._stop.wait(-lag):
                        return "stop"
                    if lag > 1.0:  # far behind (slow decode): re-anchor instead of bursting to catch up
                        pace = (time.monotonic(), t)
                frame = Frame(image, self._media_index, t, self._capture_time(), self._segment)
                self._media_index += 1
            else:
                if read_s < 0.5 / nominal and time.monotonic() < opening_until:
                    with self._cond:  # buffered before the first live frame: received, and dropped
                        self._captured += 1
                        self._dropped += 1
                    continue
                opening_until = -math.inf
                t = now = self._capture_time()
                if self._stream_clock is not None:
                    t = self._stream_clock(float(cap.get(cv2.CAP_PROP_POS_MSEC)), now, self._last_stamp)
                self._last_stamp = t
                frame = Frame(image, self._captured, t, now)
            hold = self._burst_gate.hold_s(time.monotonic()) if self._burst_gate is not None else 0.0
            if not self._put(frame, gen, hold):
                return "stop"
        return "stop"

    def _capture_time(self) -> float:
        mono = time.monotonic()
        t, wall = self._anchor + mono, time.time()
        if wall - t > 1.0:  # the wall clock stepped forward (NTP): follow it; never step back
            self._anchor, t = wall - mono, wall
        t = max(t, self._last_t)
        self._last_t = t
        return t

    def _put(self, frame: Frame, gen: int, hold_s: float = 0.0) -> bool:
        """Hand ``frame`` over (replacing one not yet taken, unless lossless), takeable after ``hold_s``."""
        with self._cond:
            if self._lossless:
                while self._slot is not None and self._current(gen):
                    self._cond.wait(0.5)
                if not self._current(gen):
                    return False
            elif self._slot is not None:
                self._dropped += 1  # the consumer never saw it: the newer frame wins
            self._slot = frame
            self._slot_ready = time.monotonic() + hold_s
            self._captured += 1
            self._times.append(frame.captured_at)
            self._last_frame_time = frame.captured_at
            if self._state != "online":
                self._state = "online"
            self._cond.notify_all()
            return True


def make_source(url: str, options: SourceOptions | None = None) -> VideoSource:
    """Build (but do not start) the source for ``url``; raises :class:`SourceError` for a bad URL."""
    return VideoSource(url, options)


with contextlib.suppress(AttributeError):  # keep FFmpeg's per-frame warnings out of service logs
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
