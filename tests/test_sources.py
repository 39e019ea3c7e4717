"""Frame sources against real files and real HTTP MJPEG and RTSP cameras on 127.0.0.1."""

from __future__ import annotations

import random
import time
from pathlib import Path

import numpy as np
import pytest
from _live_sources import MjpegServer, RtspServer, decode_counter, write_video

from workers.backoff import Backoff
from workers.sources import BurstGate, SourceError, SourceOptions, StreamClock, VideoSource, parse_source

CAMERAS = pytest.mark.parametrize("camera", [MjpegServer, RtspServer], ids=["http-mjpeg", "rtsp"])
FAST_RETRY = {"backoff_initial_s": 0.05, "backoff_max_s": 0.3, "open_timeout_s": 2.0}


def drain(src: VideoSource, limit_s: float = 30.0, pause_s: float = 0.0) -> list:
    frames, deadline = [], time.monotonic() + limit_s
    while time.monotonic() < deadline:
        f = src.read(timeout=0.5)
        if f is None:
            if src.ended:
                return frames
            continue
        frames.append(f)
        if pause_s:
            time.sleep(pause_s)
    raise AssertionError(f"source did not end within {limit_s} s ({len(frames)} frames)")


def wait_for(pred, limit_s: float, what: str, step: float = 0.05) -> None:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(step)
    raise AssertionError(f"timed out after {limit_s} s waiting for {what}")


def read_counters(src: VideoSource, n: int, limit_s: float = 15.0) -> list[int]:
    out, deadline = [], time.monotonic() + limit_s
    while len(out) < n and time.monotonic() < deadline:
        f = src.read(timeout=0.5)
        if f is not None:
            out.append(decode_counter(f.image))
    assert len(out) == n, f"got only {len(out)} of {n} frames"
    return out


# ---- parsing and back-off ----------------------------------------------------------------


def test_parse_source_kinds_and_bad_urls() -> None:
    assert parse_source("rtsp://cam.local:554/live") == ("rtsp", "rtsp://cam.local:554/live")
    assert parse_source("https://x/stream.mjpg")[0] == "http"
    assert parse_source("file:///data/v.mp4?loop=1") == ("file", "/data/v.mp4")
    assert parse_source("videos/a.mp4") == ("file", "videos/a.mp4")
    with pytest.raises(SourceError, match="unsupported source scheme 'ftp'"):
        parse_source("ftp://host/v.mp4")
    with pytest.raises(SourceError, match="no host"):
        parse_source("rtsp:///live")
    with pytest.raises(SourceError, match="non-empty"):
        parse_source("  ")
    with pytest.raises(SourceError, match="stall_timeout_s must be > 0"):
        SourceOptions(stall_timeout_s=0)


def test_backoff_grows_exponentially_capped_with_bounded_jitter() -> None:
    b = Backoff(initial=0.5, cap=4.0, factor=2.0, jitter=0.25, rng=random.Random(7))
    bases = [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    delays = [b.next_delay() for _ in bases]
    for d, base in zip(delays, bases, strict=True):
        assert base * 0.75 <= d <= base
    assert len(set(delays)) == len(delays)  # jittered, not lock-step
    b.reset()
    assert b.peek() == 0.5
    with pytest.raises(ValueError, match="invalid back-off"):
        Backoff(initial=2.0, cap=1.0)


# ---- files -------------------------------------------------------------------------------


def test_file_plays_at_its_frame_rate_with_media_timestamps(tmp_path: Path) -> None:
    n, fps = 20, 20.0
    path = write_video(tmp_path / "v.avi", n, fps)
    t0 = time.monotonic()
    with VideoSource(str(path), SourceOptions(realtime=True)) as src:
        frames = drain(src)
        st = src.status()
    elapsed = time.monotonic() - t0
    # Paced like a camera: it cannot have handed out the last frame before its media time.
    assert elapsed >= (n - 1) / fps
    assert st.frames_captured == n and st.state == "ended" and st.media_fps == fps
    assert st.frames_captured == st.frames_delivered + st.dropped
    for f in frames:
        assert decode_counter(f.image) == f.index
        assert f.t == pytest.approx(f.index / fps, abs=1e-12)
    assert [f.index for f in frames] == sorted({f.index for f in frames})


def test_file_as_fast_as_possible_hands_over_every_frame(tmp_path: Path) -> None:
    n, fps = 40, 2.0  # at its own rate this file would take 19.5 s
    path = write_video(tmp_path / "v.avi", n, fps)
    t0 = time.monotonic()
    with VideoSource(str(path), SourceOptions(realtime=False)) as src:
        frames = drain(src, pause_s=0.005)  # a slow consumer: fast mode waits for it, nothing dropped
        st = src.status()
    assert time.monotonic() - t0 < (n - 1) / fps / 2
    assert [decode_counter(f.image) for f in frames] == list(range(n))
    assert [f.t for f in frames] == [i / fps for i in range(n)]
    assert st.dropped == 0 and st.frames_delivered == n


def test_file_loop_keeps_media_time_increasing(tmp_path: Path) -> None:
    n, fps = 10, 10.0
    path = write_video(tmp_path / "v.avi", n, fps)
    with VideoSource(f"file://{path}", SourceOptions(realtime=False, loop=True)) as src:
        frames = [src.read(timeout=5.0) for _ in range(25)]
        assert not src.ended
    assert [f.index for f in frames] == list(range(25))
    assert [decode_counter(f.image) for f in frames] == [i % n for i in range(25)]
    assert [f.t for f in frames] == [i / fps for i in range(25)]
    # Each restart is a new segment, so the worker starts its tracks afresh instead of seeing
    # every vehicle jump back to where it was at the start of the file.
    assert [f.segment for f in frames] == [i // n for i in range(25)]


def test_realtime_file_under_a_slow_consumer_drops_and_counts(tmp_path: Path) -> None:
    n, fps = 45, 30.0
    path = write_video(tmp_path / "v.avi", n, fps)
    with VideoSource(str(path), SourceOptions(realtime=True)) as src:
        frames = drain(src, pause_s=0.12)  # ~8 fps consumer on a 30 fps "camera"
        st = src.status()
    assert st.frames_captured == n
    assert st.dropped > 0
    assert st.frames_captured == st.frames_delivered + st.dropped  # every frame accounted for
    idx = [f.index for f in frames]
    assert idx == sorted(set(idx)) and max(b - a for a, b in zip(idx, idx[1:], strict=False)) > 1
    assert all(f.t == f.index / fps for f in frames)  # dropped frames leave true timestamps


def test_missing_file_reports_error_and_retries(tmp_path: Path) -> None:
    missing = tmp_path / "nope.avi"
    with VideoSource(str(missing), SourceOptions(**FAST_RETRY)) as src:
        wait_for(lambda: (s := src.status()).failed_opens >= 2 and s.state == "error", 5.0, "two failed opens")
        assert "does not exist" in (src.status().last_error or "")
        write_video(missing, 5, 25.0)  # the file appears: the source picks it up
        counters = read_counters(src, 1)
    assert counters[0] in range(5)


# ---- live cameras: HTTP MJPEG and RTSP (RTP/JPEG over TCP) --------------------------------


@CAMERAS
def test_live_stream_keeps_only_the_newest_frame(camera: type) -> None:
    with camera(fps=40) as cam, VideoSource(cam.url, SourceOptions(**FAST_RETRY)) as src:
        first = src.read(timeout=5.0)
        assert first is not None
        got = [first]
        for _ in range(6):
            time.sleep(0.15)  # ~6 frames arrive meanwhile; only the last one may be handed over
            before = time.time()
            f = src.read(timeout=5.0)
            assert f is not None and f.captured_at <= time.time()
            assert before - f.captured_at < 1.0  # it is recent, not a backlog
            got.append(f)
        st = src.status()
    counters = [decode_counter(f.image) for f in got]
    assert counters == sorted(set(counters)) and counters[-1] - counters[0] > len(got)
    if camera is MjpegServer:
        assert all(f.t == f.captured_at for f in got)  # no timestamps of its own: wall-clock capture time
    else:  # RTSP: the stream's own times, on the wall clock's scale
        assert all(abs(f.t - f.captured_at) < 2.0 for f in got) and [f.t for f in got] == sorted(f.t for f in got)
    assert [f.index for f in got] == sorted(set(f.index for f in got))
    assert st.dropped > 0 and st.frames_captured >= st.frames_delivered + st.dropped
    assert st.frames_captured - (st.frames_delivered + st.dropped) <= 1  # at most one in the slot
    assert st.fps > 0 and st.state == "online"


@CAMERAS
def test_live_stream_that_goes_away_comes_back_by_reconnecting(camera: type) -> None:
    cam = camera(fps=25).start()
    try:
        with VideoSource(cam.url, SourceOptions(stall_timeout_s=2.0, **FAST_RETRY)) as src:
            before = read_counters(src, 3)
            cam.stop()  # the camera goes away (connection cut, port closed)
            wait_for(lambda: src.status().failed_opens >= 1, 10.0, "a failed reconnect")
            assert src.status().state in ("reconnecting", "stalled")
            cam.start()  # and comes back on the same address
            after = read_counters(src, 3)
            st = src.status()
        assert min(after) > max(before)  # frames from the new connection
        assert st.reconnects >= 1 and st.state == "online" and cam.connections >= 2
    finally:
        cam.stop()


def test_stream_clock_spaces_a_burst_by_its_stamps_and_never_goes_back() -> None:
    clock = StreamClock()
    clock.reset(25.0)
    t, out = 0.0, []
    # 20 buffered frames grabbed within 10 ms (stamps 40 ms apart; the first two both say 0), then live ones
    stamps = [0.0, 0.0] + [40.0 * k for k in range(2, 20)] + [40.0 * k for k in range(20, 30)]
    grabs = [1000.0 + 0.0005 * k for k in range(20)] + [1000.0 + 0.04 * (k - 19) for k in range(20, 30)]
    for ms, g in zip(stamps, grabs, strict=True):
        t = clock(ms, g, t)
        out.append(t)
    steps = np.diff(out)
    assert out[0] == 1000.0 and np.all(steps >= 0.03) and np.all(steps <= 0.05), steps
    # no stamps at all (NaN): grab times, never closer than the nominal interval
    clock.reset(25.0)
    assert clock(float("nan"), 2000.0, t) == 2000.0  # (the grab time: later than the last frame's + 40 ms)
    assert clock(float("nan"), 2000.001, 2000.0) == pytest.approx(2000.04)
    # a stream whose clock jumps 1 h ahead: re-anchored on the grab time, time going on
    clock.reset(25.0)
    a = clock(0.0, 3000.0, 2000.04)
    b = clock(40.0, 3000.04, a)
    c = clock(3_600_000.0, 3000.08, b)
    assert (a, b) == (3000.0, pytest.approx(3000.04)) and c == pytest.approx(3000.08)


def _frames_around_a_reconnect(camera: type, n: int) -> tuple[list, list, object, object]:
    """``n`` frames read as fast as they come from a fresh connection to ``camera`` (fps 25), ``n`` more after
    it went away and came back, the source's status at the end, and the camera."""

    def take(src: VideoSource) -> list:
        out: list = []
        while len(out) < n:
            f = src.read(timeout=5.0)
            assert f is not None, f"got only {len(out)} of {n} frames"
            out.append(f)
        return out

    cam = camera(fps=25).start()
    try:
        with VideoSource(cam.url, SourceOptions(stall_timeout_s=2.0, **FAST_RETRY)) as src:
            first = take(src)
            cam.stop()
            wait_for(lambda: src.status().failed_opens >= 1, 10.0, "a failed reconnect")
            cam.start()
            return first, take(src), src.status(), cam
    finally:
        cam.stop()


def _per_frame(run: list, when: str) -> list[float]:
    """Seconds per camera frame between the frames handed over one after another (``when``: t or captured_at)."""
    return [(getattr(b, when) - getattr(a, when)) / (b.index - a.index) for a, b in zip(run, run[1:], strict=False)]


def test_rtsp_frames_keep_the_streams_spacing_and_the_cameras_time_through_a_reconnect() -> None:
    """OpenCV hands over the frames it buffered while opening within milliseconds.  Their grab times would
    bunch them (a car 1 m on in 0.5 ms: 7200 km/h), and a clock anchored on the first of them ran 0.85 s
    ahead of the camera; they are dropped, and the frames' times are the stream's (RTP) ones, 1/25 s
    apart, on the camera's wall clock."""
    first, second, st, cam = _frames_around_a_reconnect(RtspServer, 30)
    for run in (first, second):
        per_frame = _per_frame(run, "t")
        assert all(0.02 <= dt <= 0.08 for dt in per_frame), per_frame  # the camera's 40 ms, give or take
        ahead = [f.t - cam.sent_at[decode_counter(f.image)] for f in run]
        assert all(-0.05 <= a <= 0.15 for a in ahead), ahead  # taken then, delivered a little later
    assert st.dropped >= 10  # (the openings' bursts were there)
    assert second[0].t > first[-1].t  # and time goes on across the reconnect


def test_burst_gate_holds_what_may_begin_or_continue_a_burst_and_learns_the_pace() -> None:
    gate = BurstGate()
    gate.reset(25.0)
    assert gate.hold_s(100.0) == pytest.approx(0.02)  # a connection's first frame
    assert gate.hold_s(100.0005) == pytest.approx(0.02)  # bunched with it
    assert gate.hold_s(100.04) == 0.0  # at the camera's pace: at once
    assert gate.hold_s(100.5) == pytest.approx(0.02, rel=0.01)  # after a pause, a burst may follow
    for k in range(1, 60):  # a 10 fps camera behind a nominal 25: its interval is learnt
        gate.hold_s(100.5 + 0.1 * k)
    assert gate.hold_s(106.5) == 0.0  # 0.1 s is its pace now
    assert gate.hold_s(106.52) == pytest.approx(0.05, rel=0.05)  # and a frame 20 ms on is bunched: held


def test_http_frames_that_come_together_are_not_handed_over_bunched() -> None:
    """The test MJPEG camera's first frames after each connect arrive within a millisecond; an idle
    consumer gets the newest of them, never two frames grabbed a millisecond apart (which carry no
    times of their own: their grab times would be all the pipeline has)."""
    first, second, st, cam = _frames_around_a_reconnect(MjpegServer, 20)
    for run in (first, second):
        assert min(_per_frame(run, "t")) >= 0.02, _per_frame(run, "t")  # the camera's 40 ms, give or take
        assert all(f.t == f.captured_at for f in run)  # (grab times: MJPEG has none of its own)
        ahead = [f.t - cam.sent_at[decode_counter(f.image)] for f in run]
        assert all(-0.05 <= a <= 0.15 for a in ahead), ahead  # (its opening buffers a frame or two, not 0.85 s)
    assert st.dropped >= 2  # the bunched ones replaced in the slot before anyone took them


@CAMERAS
def test_stalled_stream_is_detected_and_reconnected(camera: type) -> None:
    with camera(fps=25) as cam, VideoSource(cam.url, SourceOptions(stall_timeout_s=0.6, **FAST_RETRY)) as src:
        before = read_counters(src, 3)
        cam.stall()  # connection stays open, nothing more is sent
        wait_for(lambda: src.status().stalls >= 1, 10.0, "the stall to be detected")
        after = read_counters(src, 3)  # served by a fresh connection
        st = src.status()
    assert min(after) > max(before)
    assert st.stalls >= 1 and st.reconnects >= 1 and cam.connections >= 2
