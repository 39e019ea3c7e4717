"""The speed work on the detect stage and the analyze loop changes no result.

* the shadow reclassification (flat gathers, work in the candidates' bounding box) against the plain
  full-frame formulation it replaced, on random masks with blobs cut by the frame border;
* `MotionDetector.prepare` + `detect(..., prepared=)` against `detect` alone;
* `service.video.in_thread`: order, errors at the item that raised, producer stopped on early exit;
* `analyze_video` with decoding, detection and the rest overlapped in threads against the plain loop.
"""

from __future__ import annotations

import copy
import math
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.detect.base import DetectorError
from service.detect.motion import DARK_SCENE_LEVEL, LIGHTING_TOLERANCE, MotionDetector, _median_u8
from service.detect.shadow_model import BINS, MAX_SHADOW_RATIO, ShadowBand, ShadowModel
from service.detect.toyscene import render_toy_scene
from service.video import in_thread


def _reference_reclassify(fg: np.ndarray, small: np.ndarray, bg: np.ndarray, shadows: ShadowModel, t: float) -> None:
    """Shadow reclassification done over the whole frame with (y, x) indexing (the straightforward form)."""
    pts = cv2.findNonZero(cv2.compare(fg, 127, cv2.CMP_EQ))
    if pts is None:
        shadows.update(np.zeros(0), t)
        return
    pts = pts.reshape(-1, 2)
    if shadows.ready and shadows.band is None and len(pts) > 4000:
        pts = pts[:: len(pts) // 4000]
    xs, ys = pts[:, 0], pts[:, 1]
    ratio = (small[ys, xs].sum(axis=1, dtype=np.float32) + 3.0) / (bg[ys, xs].sum(axis=1, dtype=np.float32) + 3.0)
    shadows.update(ratio, t)
    band = shadows.band
    if band is None:
        if float(np.median(bg[::4, ::4].astype(np.float64).mean(axis=2))) < DARK_SCENE_LEVEL:  # night: no sun
            every = cv2.findNonZero(cv2.compare(fg, 127, cv2.CMP_EQ)).reshape(-1, 2)
            _reference_join(fg, every[:, 0], every[:, 1])
        return
    shadow = shadows.is_shadow(ratio)
    if shadow.any():
        core = np.zeros(fg.shape, np.uint8)
        core[ys[shadow], xs[shadow]] = 1
        near = cv2.dilate(core, np.ones((3, 3), np.uint8))[ys, xs].astype(bool)
        shadow |= near & (ratio >= band.lo)
    step = max(1, int(math.sqrt(small.shape[0] * small.shape[1] / 2000)))
    g_num = small[::step, ::step].sum(axis=2, dtype=np.float32) + 3.0
    g_den = bg[::step, ::step].sum(axis=2, dtype=np.float32) + 3.0
    overall = float(np.median(g_num / g_den))
    dev = np.abs(ratio / overall - 1.0)
    body = ~shadow & (dev > LIGHTING_TOLERANCE)
    if abs(overall - 1.0) <= LIGHTING_TOLERANCE / 2:
        faint = ~shadow & ~body & (dev > LIGHTING_TOLERANCE / 2)
        grid = np.zeros(fg.shape, np.uint8)
        grid[ys[faint], xs[faint]] = 1
        kept = cv2.morphologyEx(grid, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8), borderValue=0)
        body |= faint & kept[ys, xs].astype(bool)
    if body.any():
        _reference_join(fg, xs[body], ys[body])


def _reference_join(fg: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> None:
    """Candidates (xs, ys) 8-connected to foreground through each other become foreground (whole frame)."""
    grown = cv2.compare(fg, 255, cv2.CMP_EQ)
    grown[ys, xs] = 128
    n, labels = cv2.connectedComponents(grown, connectivity=8)
    has_fg = np.zeros(n, bool)
    has_fg[labels[grown == 255]] = True
    take = has_fg[labels[ys, xs]]
    fg[ys[take], xs[take]] = 255


def _reference_band(m: ShadowModel) -> ShadowBand | None:
    """The band read off the histogram with numpy throughout (the straightforward form)."""
    h = m.hist
    lo_bin, hi_bin = max(int(m.min_ratio * BINS), 0), int(MAX_SHADOW_RATIO * BINS)
    if hi_bin <= lo_bin:
        return None
    p = lo_bin + int(np.argmax(h[lo_bin:hi_bin]))
    top = h[p]
    if top <= 0:
        return None
    a = b = p
    while a - 1 >= 0 and h[a - 1] >= 0.3 * top and p - a < 4:
        a -= 1
    while b + 1 < BINS and h[b + 1] >= 0.3 * top and b - p < 4:
        b += 1
    around = np.concatenate([h[max(a - 12, 0) : a], h[b + 1 : b + 13]])
    floor = float(np.median(around)) if around.size else 0.0
    sharp = top / max(floor, 1e-9 * top, 1e-12)
    if sharp < m.min_sharpness:
        return None
    return ShadowBand(lo=(a - 1) / BINS, hi=(b + 2) / BINS, peak=(p + 0.5) / BINS, sharpness=float(sharp))


def test_shadow_band_matches_the_numpy_form() -> None:
    rng = np.random.default_rng(3)
    found = 0
    for k in range(400):
        m = ShadowModel(min_ratio=float(rng.choice([0.0, 0.3, 0.5, 0.84, 0.9])), min_mass=0.0)
        h = rng.exponential(50.0, BINS) * (rng.random(BINS) < rng.uniform(0.2, 1.0))
        if k % 2:  # a sharp peak, sometimes at the edges of the searched range or of the histogram
            p = int(rng.choice([0, 1, 50, 83, 84, 98, 99]))
            h[p] += rng.uniform(0, 5000)
            h[min(p + 1, BINS - 1)] += rng.uniform(0, 3000)
        if k % 7 == 0:
            h[rng.random(BINS) < 0.5] = 0.0
        m.hist = h.copy()
        got, want = m._band(), _reference_band(m)
        assert got == want, f"case {k}: {got} != {want}"
        found += got is not None
    assert 50 < found < 350  # both outcomes are exercised


def _random_state(rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """fg (0 / 127 / 255), frame and background: vehicles with shadow-candidate skirts, lone candidate
    patches (some far from any vehicle), and blobs running over every border of the frame."""
    bg = rng.integers(60, 200, (h, w, 3), dtype=np.uint8)
    fg = np.zeros((h, w), np.uint8)
    for _ in range(rng.integers(1, 7)):
        x, y = int(rng.integers(-10, w)), int(rng.integers(-10, h))
        bw, bh = int(rng.integers(4, 30)), int(rng.integers(4, 20))
        pad = int(rng.integers(0, 5))
        fg[max(y - pad, 0) : max(y + bh + pad, 0), max(x - pad, 0) : max(x + bw + pad, 0)] = 127
        fg[max(y, 0) : max(y + bh, 0), max(x, 0) : max(x + bw, 0)] = 255
    for _ in range(rng.integers(0, 5)):
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        fg[y : y + int(rng.integers(1, 8)), x : x + int(rng.integers(1, 8))] = 127
    fg[rng.random((h, w)) < 0.01] = 127  # speckle
    # candidate darkening: the scene's shadow ratio, random body shades, or the frame's overall shade
    kind = rng.integers(0, 3, (h, w))
    factor = np.where(kind == 0, 0.545, np.where(kind == 1, rng.uniform(0.3, 1.0, (h, w)), 1.0))
    small = bg.astype(np.float64)
    cand = fg == 127
    small[cand] *= factor[cand][:, None]
    small[fg == 255] = rng.integers(0, 255, (int((fg == 255).sum()), 3))
    return fg, np.clip(small, 0, 255).astype(np.uint8), bg


def _with_band() -> ShadowModel:
    m = ShadowModel(min_ratio=0.5)
    m.update(np.full(30000, 0.545, dtype=np.float32), 0.0)
    assert m.band is not None
    return m


@pytest.mark.parametrize(("banded", "night"), [(True, False), (False, False), (False, True)])
def test_shadow_reclassification_matches_the_full_frame_form(banded: bool, night: bool) -> None:
    rng = np.random.default_rng(11 if banded else 13 if night else 12)
    det = MotionDetector()
    joined = 0
    for k in range(60):
        h, w = (int(rng.integers(20, 120)), int(rng.integers(20, 160))) if k % 3 else (90, 160)
        fg, small, bg = _random_state(rng, h, w)
        if night:  # the same scene six times darker: no sun, so no cast shadow to keep out
            bg, small = bg // 6, small // 6
        model = _with_band() if banded else ShadowModel(min_ratio=0.5, min_mass=10.0)
        ref_model = copy.deepcopy(model)
        det.shadows, det._bg, det._bg_age, det._bg_derived = model, bg, 1, {}
        got, want = fg.copy(), fg.copy()
        det._reclassify_shadows(got, small, 1.0)
        _reference_reclassify(want, small, bg, ref_model, 1.0)
        assert np.array_equal(got, want), f"case {k}: {int((got != want).sum())} pixels differ"
        assert np.array_equal(model.hist, ref_model.hist)
        if banded or night:
            assert (got == 255).sum() >= (fg == 255).sum()
        joined += int((got == 255).sum() - (fg == 255).sum())
    if night:
        assert joined > 0  # the dark path ran: candidates touching a blob became foreground


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 20, 25, 26, 50])
def test_seed_median_is_numpys(n: int) -> None:
    rng = np.random.default_rng(n)
    stack = rng.integers(0, 256, (n, 23, 31, 3), dtype=np.uint8)
    stack[:, :4] = 255  # the extremes of the range
    stack[:, 4:7] = 0
    stack[:, 7:9] = rng.choice(np.array([0, 255], np.uint8), (n, 2, 31, 3))
    assert np.array_equal(_median_u8(stack), np.median(stack, axis=0).astype(np.uint8))


def test_prepared_frames_give_the_same_detections() -> None:
    plain, split = MotionDetector(), MotionDetector()
    n = 0
    for i, (frame, t, _truth) in enumerate(render_toy_scene(960, 540, duration_s=4.0, fps=25.0, seed=5)):
        a = plain.detect(frame, t)
        b = split.detect(frame, t, prepared=split.prepare(frame))
        assert len(a) == len(b), f"frame {i}"
        for p, q in zip(a, b, strict=True):
            assert np.array_equal(p.box, q.box) and np.array_equal(p.contour, q.contour) and p.score == q.score
        n += len(a)
    assert n > 0, "the toy scene produced no detection: the comparison says nothing"


def test_prepared_frame_of_the_wrong_size_is_refused() -> None:
    det = MotionDetector(work_width=320)
    frame = np.zeros((180, 640, 3), np.uint8)
    assert det.prepare(frame).shape == (90, 320, 3)
    with pytest.raises(DetectorError, match="prepared frame"):
        det.detect(frame, 0.0, prepared=np.zeros((180, 640, 3), np.uint8))


def test_in_thread_keeps_order_and_raises_at_the_failing_item() -> None:
    assert list(in_thread(iter(range(50)), prefetch=3)) == list(range(50))

    def failing():
        yield 1
        yield 2
        raise ValueError("item 3 is bad")

    got = []
    with pytest.raises(ValueError, match="item 3 is bad"):
        for x in in_thread(failing(), prefetch=8):
            got.append(x)
    assert got == [1, 2]


def test_in_thread_stops_its_producer_when_the_consumer_leaves() -> None:
    closed = threading.Event()

    def endless():
        try:
            k = 0
            while True:
                yield k
                k += 1
        finally:
            closed.set()

    it = in_thread(endless(), prefetch=2)
    assert [next(it) for _ in range(5)] == [0, 1, 2, 3, 4]
    it.close()
    assert closed.wait(5.0), "the producer's generator was not closed"


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from service.synth.render import render_scene
    from service.synth.scenes import make_scene

    scene = tmp_path_factory.mktemp("speed_scene")
    render_scene(make_scene("steady", seed=4, duration=7.0, width=640, height=360), scene, progress=False)
    return scene


def test_overlapped_analyze_writes_what_the_plain_loop_writes(small_scene: Path, tmp_path: Path) -> None:
    from service.analyze import analyze_video
    from service.calibration_file import load_calibration
    from service.detect.base import make_detector

    cal = load_calibration(small_scene / "calibration.json")
    runs = {}
    for overlap in (False, True):
        out = tmp_path / f"overlap_{overlap}"
        s = analyze_video(small_scene / "video.mp4", cal, make_detector("motion"), out, overlap=overlap)
        runs[overlap] = (out, s)
    (a, sa), (b, sb) = runs[False], runs[True]
    assert sa.frames == sb.frames > 0
    for name in ("states.jsonl", "alerts.jsonl", "system.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert any('"vehicles":[{' in line for line in (b / "states.jsonl").read_text().splitlines())
    assert sb.timing_ms["detect"] > 0
