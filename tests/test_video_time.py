"""Frame times come from the container's timestamps: dropped frames and variable frame rates are measured
in true seconds, constant-rate files exactly as index / fps."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.synth.render import render_scene
from service.synth.scenes import make_scene
from service.video import FrameClock, frames


def test_clock_keeps_the_nominal_times_of_a_constant_rate_file_bit_for_bit() -> None:
    clock = FrameClock(25.0)
    for k in range(500):
        assert clock(k * 40.0, k) == k / 25.0
    ms_rounded = FrameClock(30000 / 1001)  # 29.97 fps stamped in whole milliseconds
    for k in range(300):
        assert ms_rounded(round(k * 1001 / 30.0), k) == k / (30000 / 1001)


def test_clock_follows_gaps_offsets_and_missing_timestamps() -> None:
    clock = FrameClock(20.0)  # a file that says 20 fps: 25 fps with every second frame of 2.4-4.8 s gone
    stamps = (
        [k * 40.0 for k in range(60)] + [2400.0 + 80.0 * k for k in range(30)] + [4800.0 + 40.0 * k for k in range(10)]
    )
    t = [clock(ms, k) for k, ms in enumerate(stamps)]
    np.testing.assert_allclose(t, np.array(stamps) / 1000.0, atol=1e-9)
    late = FrameClock(25.0)  # a recording that starts 3600 s into its stream: times count from its first frame
    assert [late(3_600_000.0 + 40.0 * k, k) for k in range(3)] == [0.0, 0.04, 0.08]
    broken = FrameClock(25.0)  # no timestamps, one stamp that goes back: one nominal interval on
    times = [broken(float("nan"), 0), broken(-1.0, 1), broken(80.0, 2), broken(40.0, 3), broken(160.0, 4)]
    np.testing.assert_allclose(times, [0.0, 0.04, 0.08, 0.12, 0.16], atol=1e-12)


@pytest.fixture(scope="module")
def dropped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[int]]:
    """A rendered 25 fps scene, and the same re-encoded with every second frame of frames 60-119 dropped."""
    if shutil.which("ffmpeg") is None:
        pytest.skip("needs the ffmpeg command (apt-get install ffmpeg) to write a file that dropped frames")
    root = tmp_path_factory.mktemp("vfr")
    scene = root / "scene"
    render_scene(make_scene("steady", seed=2, duration=8.0, width=960, height=540), scene, progress=False)
    vfr = root / "dropped.mp4"
    keep = [n for n in range(200) if not (60 <= n < 120 and n % 2)]
    subprocess.run(
        ["ffmpeg", "-loglevel", "error", "-y", "-i", str(scene / "video.mp4"), "-vf",
         "select='not(between(n\\,60\\,119)*mod(n\\,2))'", "-fps_mode", "passthrough", "-c:v", "libx264",
         "-preset", "ultrafast", "-qp", "10", str(vfr)],
        check=True,
    )  # fmt: skip
    return scene, vfr, keep


def test_frames_of_a_file_that_dropped_frames_carry_their_true_times(dropped) -> None:
    _, vfr, keep = dropped
    info, it = frames(vfr)
    assert info.fps != pytest.approx(25.0, abs=1)  # the container's rate is only the average over the gap
    got = [(idx, t) for idx, t, *_ in it]
    assert [idx for idx, _ in got] == list(range(len(keep)))
    np.testing.assert_allclose([t for _, t in got], np.array(keep) / 25.0, atol=1e-3)


def test_speeds_across_dropped_frames_are_true(dropped, tmp_path: Path) -> None:
    """analyze of the file that dropped frames reads the speeds the truth has, through the gap and after it."""
    scene, vfr, keep = dropped
    out = tmp_path / "a"
    cal = scene / "calibration.json"
    res = subprocess.run(
        [sys.executable, "-m", "crashcast", "analyze", str(vfr), "-c", str(cal), "-o", str(out), "-q"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    truth = json.loads((scene / "truth.json").read_text())
    errs = []
    for line in (out / "states.jsonl").read_text().splitlines():
        st = json.loads(line)
        n = keep[st["frame"]]  # the original frame this one is
        assert st["t"] == pytest.approx(n / 25.0, abs=1e-3)
        if n < 60:
            continue  # the warm-up; the gap starts at frame 60 and its effect lasts after it
        here = [(v["x_m"][v["frame"].index(n)], v["y_m"][v["frame"].index(n)], v["speed_kmh"][v["frame"].index(n)])
                for v in truth["vehicles"] if n in v["frame"]]  # fmt: skip
        for e in st["vehicles"]:
            d = [np.hypot(e["x_m"] - x, e["y_m"] - y) for x, y, _ in here]
            if d and min(d) < 2.0:
                errs.append(e["speed_kmh"] - here[int(np.argmin(d))][2])
    errs = np.array(errs)
    assert len(errs) > 250  # (299 vehicle-frames within 2 m of the truth; 328 with the median warm-up seed)
    # By frame index / the container's average rate every speed would read about a fifth off (20 vs 25 fps).
    assert abs(np.median(errs)) < 2.0 and np.median(np.abs(errs)) < 3.0, (np.median(errs), np.median(np.abs(errs)))


def test_a_worker_reading_the_file_gives_its_frames_the_true_times_on_every_loop(dropped) -> None:
    from workers.sources import SourceOptions, VideoSource

    _, vfr, keep = dropped
    duration = (keep[-1] + 1) / 25.0  # the file's length: its frame count over its (average) rate
    got = []
    with VideoSource(str(vfr), SourceOptions(realtime=False, loop=True)) as src:
        while len(got) < 2 * len(keep) + 5:
            f = src.read(timeout=10.0)
            assert f is not None
            got.append((f.segment, f.t))
    first = [t for seg, t in got if seg == 0]
    np.testing.assert_allclose(first, np.array(keep) / 25.0, atol=1e-3)
    second = [t for seg, t in got if seg == 1]  # the second pass goes on from where the first ended
    np.testing.assert_allclose(second, duration + np.array(keep) / 25.0, atol=1e-3)
    assert all(b > a for (_, a), (_, b) in zip(got, got[1:], strict=False))


def test_a_worker_plays_the_file_as_it_was_recorded(dropped) -> None:
    """Played like a camera, each frame is handed over at its media time: the gap's frames, 80 ms apart
    in the recording, come 80 ms apart, the others 40 ms apart."""
    from workers.sources import SourceOptions, VideoSource

    _, vfr, keep = dropped
    got = []
    with VideoSource(str(vfr), SourceOptions(realtime=True)) as src:
        while len(got) < 100:  # through the gap (frames 60-89 of the file are its original 60-118)
            f = src.read(timeout=5.0)
            assert f is not None
            got.append(f)
    media = np.diff([f.t for f in got])
    played = np.diff([f.captured_at for f in got])
    assert {round(x, 2) for x in media} == {0.04, 0.08}
    np.testing.assert_allclose(played, media, atol=0.015)
