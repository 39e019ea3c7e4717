"""Motion detector against exact truth: the toy scene (shaded boxes with shadows), the synthetic world of
`service.synth`, and a smoke run on the real videos."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from service.detect import DetectorError, make_detector
from service.detect.motion import MotionDetector
from service.detect.onnx_models import box_iou
from service.detect.toyscene import ToyVehicle, default_vehicles, render_toy_scene
from service.types import Detection

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
W, H = 960, 540
FPS = 25.0
SCORED_FROM_S = 3.0  # after the 2 s warm-up and the first second of settling


@dataclass
class Score:
    tp: int = 0
    fn: int = 0
    fp: int = 0
    matched: int = 0
    box_err: list[np.ndarray] = field(default_factory=list)  # detection - truth, matched scored vehicles
    frames_with_dets_in_warmup: int = 0

    @property
    def recall(self) -> float:
        return self.tp / max(self.tp + self.fn, 1)

    @property
    def precision(self) -> float:
        return self.matched / max(self.matched + self.fp, 1)


def score_frame(sc: Score, dets: list[Detection], truth_boxes: np.ndarray, scored: np.ndarray) -> None:
    """One-to-one matching at IoU >= 0.5.  Recall over the `scored` truths; a detection is false when it
    matches nothing and does not overlap an unscored vehicle (partly hidden or cut by the border)."""
    db = np.array([d.box for d in dets]).reshape(-1, 4)
    iou = box_iou(db, truth_boxes) if len(db) and len(truth_boxes) else np.zeros((len(db), len(truth_boxes)))
    r, c = linear_sum_assignment(-iou) if iou.size else (np.zeros(0, int), np.zeros(0, int))
    good = iou[r, c] >= 0.5
    match = dict(zip(c[good].tolist(), r[good].tolist(), strict=True))
    for j in np.flatnonzero(scored):
        if j in match:
            sc.tp += 1
            sc.box_err.append(db[match[j]] - truth_boxes[j])
        else:
            sc.fn += 1
    hit = set(match.values())
    for i in range(len(db)):
        if i in hit:
            sc.matched += 1
        elif not np.any(iou[i, ~scored] > 0.1):
            sc.fp += 1


@dataclass
class ToyRun:
    score: Score
    last_dets: list[Detection]
    last_truths: list


def run_toy(detectors: dict[str, tuple[MotionDetector, int]], duration: float = 5.0) -> dict[str, ToyRun]:
    """Feed one rendering of the toy scene to several detectors, each every `step`-th frame."""
    runs = {k: ToyRun(Score(), [], []) for k in detectors}
    for i, (frame, t, truths) in enumerate(render_toy_scene(W, H, duration_s=duration, fps=FPS, seed=3)):
        tb = np.array([tr.box for tr in truths]).reshape(-1, 4)
        scored = np.array([tr.fully_visible for tr in truths], bool)
        for name, (det, step) in detectors.items():
            if i % step:
                continue
            dets = det.detect(frame, t)
            runs[name].last_dets, runs[name].last_truths = dets, truths
            if t < SCORED_FROM_S:
                runs[name].score.frames_with_dets_in_warmup += int(bool(dets) and t < det.warmup_s)
                continue
            score_frame(runs[name].score, dets, tb, scored)
    return runs


def by_size(box: np.ndarray, area: float) -> str:
    return "truck" if box[2] - box[0] > 100 else "car"


@pytest.fixture(scope="module")
def toy() -> dict[str, ToyRun]:
    return run_toy(
        {
            "default": (MotionDetector(), 1),
            "refined": (MotionDetector(refine=True), 1),
            "no_shadow_suppression": (MotionDetector(detect_shadows=False), 1),
            "half_rate": (MotionDetector(size_to_class=by_size), 2),  # every other frame: 12.5 fps
            "knn": (MotionDetector(algorithm="knn"), 3),
        }
    )


def test_recall_and_precision_on_the_toy_scene(toy: dict[str, ToyRun]) -> None:
    for name in ("default", "refined"):
        sc = toy[name].score
        assert sc.tp + sc.fn > 150, "the scene must hold enough fully visible vehicles to score"
        assert sc.recall >= 0.97, (name, sc.recall, sc.tp, sc.fn)
        assert sc.precision >= 0.97, (name, sc.precision, sc.fp)


def test_boxes_exclude_shadows(toy: dict[str, ToyRun]) -> None:
    """The shadow reaches a quarter of the vehicle's height below it: the box bottom must stay on the vehicle."""
    for name in ("default", "refined"):
        err = np.array(toy[name].score.box_err)
        assert np.percentile(np.abs(err[:, 3]), 95) <= 3.0, name
    err = np.array(toy["default"].score.box_err)
    assert np.percentile(np.abs(err), 90, axis=0).max() <= 4.0  # all four sides (work scale 1.5)
    # the same model keeping MOG2's shadow label as foreground: boxes grow into the shadow
    err = np.array(toy["no_shadow_suppression"].score.box_err)
    assert len(err) == 0 or np.median(err[:, 3]) > 8.0


def test_no_detections_during_warm_up(toy: dict[str, ToyRun]) -> None:
    assert all(run.score.frames_with_dets_in_warmup == 0 for run in toy.values())


def test_timestamps_not_frame_counts(toy: dict[str, ToyRun]) -> None:
    """Every other frame dropped (12.5 fps): learning follows the timestamps, detection is unchanged."""
    sc = toy["half_rate"].score
    assert sc.tp + sc.fn > 70 and sc.recall >= 0.97 and sc.precision >= 0.97


def test_knn_backend_also_detects(toy: dict[str, ToyRun]) -> None:
    sc = toy["knn"].score
    assert sc.tp + sc.fn > 40 and sc.recall >= 0.9 and sc.precision >= 0.9


def test_size_to_class_hook(toy: dict[str, ToyRun]) -> None:
    dets = toy["half_rate"].last_dets
    assert dets and all(d.cls == by_size(d.box, 0.0) for d in dets)


def test_contours_are_full_resolution_outlines(toy: dict[str, ToyRun]) -> None:
    dets, truths = toy["default"].last_dets, toy["default"].last_truths
    assert dets
    for d in dets:
        c = d.contour
        assert c.ndim == 2 and c.shape[1] == 2 and len(c) >= 4 and c.dtype == np.float64
        assert np.allclose([c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()], d.box)
        assert 0 <= d.box[0] < d.box[2] <= W and 0 <= d.box[1] < d.box[3] <= H
        assert 0.0 < d.score <= 1.0 and d.cls == "car"
    # the outline encloses its vehicle: a hexagon filling most of the truth box, not much beyond it
    tboxes = np.array([tr.box for tr in truths])
    for d in dets:
        j = int(np.argmax(box_iou(d.box[None], tboxes)[0]))
        if truths[j].fully_visible:
            tb = tboxes[j]
            area = cv2.contourArea(d.contour.astype(np.float32))
            assert 0.75 * (tb[2] - tb[0]) * (tb[3] - tb[1]) <= area <= (tb[2] - tb[0] + 4) * (tb[3] - tb[1] + 4)


def test_sudden_lighting_change_reseeds_instead_of_one_huge_blob() -> None:
    det = MotionDetector()
    after: list[int] = []
    for i, (frame, t, _) in enumerate(render_toy_scene(640, 360, duration_s=7.0, fps=FPS, seed=5)):
        if t >= 3.0:  # the sun comes out: everything 60 % brighter at once
            frame = np.clip(frame.astype(np.float32) * 1.6, 0, 255).astype(np.uint8)
        dets = det.detect(frame, t)
        if 3.0 <= t < 3.0 + det.warmup_s:
            assert dets == [], f"frame {i}: detections while re-learning the background"
        if t >= 5.5:
            after.append(len(dets))
        for d in dets:
            assert (d.box[2] - d.box[0]) * (d.box[3] - d.box[1]) < 0.25 * 640 * 360
    assert np.mean(after) >= 1.0  # detecting again after the re-seeding


def test_bad_hook_and_bad_input() -> None:
    frame = next(iter(render_toy_scene(W, H, duration_s=0.1, fps=FPS, seed=3)))[0]
    det = MotionDetector()
    det.detect(frame, 0.0)
    bad = MotionDetector(size_to_class=lambda b, a: "tank", warmup_s=0.0)
    bad.detect(frame, 0.0)
    with pytest.raises(DetectorError, match="size_to_class returned 'tank'"):
        for k in range(1, 10):
            shifted = np.roll(frame, 40 * k, axis=1)
            bad.detect(shifted, 0.04 * k)
    with pytest.raises(DetectorError, match=r"\(H, W, 3\) BGR uint8"):
        det.detect(frame.astype(np.float32), 10.0)
    with pytest.raises(DetectorError, match="frame size changed from 960x540 to 640x360"):
        det.detect(np.zeros((360, 640, 3), np.uint8), 10.0)


def test_factory_and_options() -> None:
    det = make_detector("motion", work_width=480, algorithm="knn")
    assert isinstance(det, MotionDetector) and det.work_width == 480
    with pytest.raises(DetectorError, match="unknown motion detector option.*work_widht.*accepted options: work_width"):
        make_detector("motion", work_widht=480)
    with pytest.raises(DetectorError, match="unknown detector kind 'yolo'; expected one of motion, onnx"):
        make_detector("yolo")
    with pytest.raises(DetectorError, match="'mog2' or 'knn'"):
        MotionDetector(algorithm="gmg")
    with pytest.raises(DetectorError, match="smooth_px must be a number of work pixels >= 0, got -1"):
        make_detector("motion", smooth_px=-1)
    for bad in (-0.5, float("nan"), 4.0):
        with pytest.raises(DetectorError, match=r"inset_px must be a number of full-resolution pixels in \[0, 3\]"):
            make_detector("motion", inset_px=bad)


# -- the synthetic world ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    synth = pytest.importorskip("service.synth")
    out = tmp_path_factory.mktemp("steady")
    spec = synth.make_scene("steady", seed=5, duration=8, width=960, height=540)
    return out, synth.render_scene(spec, out, progress=False).truth


def _score_synth(det: MotionDetector, video: Path, truth) -> Score:
    """Isolated, fully visible vehicles of a measurable size."""
    per_frame: dict[int, list] = {}
    for v in truth.vehicles:
        for k, f in enumerate(v.frame):
            per_frame.setdefault(f, []).append((v.image_box[k], v.fully_visible[k]))
    cap = cv2.VideoCapture(str(video))
    sc = Score()
    f = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        t = f / truth.fps
        dets = det.detect(frame, t)
        if t >= det.warmup_s + 2.5:  # the seed's ghosts of slow, far vehicles have faded
            rows = per_frame.get(f, [])
            tb = np.array([r[0] for r in rows], dtype=np.float64).reshape(-1, 4)
            area = (tb[:, 2] - tb[:, 0]) * (tb[:, 3] - tb[:, 1])
            grown = tb + np.array([-6.0, -6.0, 6.0, 6.0])  # isolated: no other vehicle within 6 px
            near = box_iou(grown, tb) > 0
            np.fill_diagonal(near, False)
            scored = np.array([r[1] for r in rows], bool) & (area >= 800) & ~near.any(axis=1)
            score_frame(sc, dets, tb, scored)
        f += 1
    cap.release()
    return sc


def _reach(det: MotionDetector, video: Path, truth) -> tuple[float, float]:
    """Median px by which the detected boxes of isolated, fully visible vehicles reach above (top) and below
    (bottom) the hull of their true 3D box corners."""
    cap = cv2.VideoCapture(str(video))
    top, bottom = [], []
    f = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        dets = det.detect(frame, f / truth.fps)
        if f / truth.fps >= det.warmup_s + 2.5 and dets:
            rows = [
                (np.asarray(v.box3d_px[k]), np.asarray(v.image_box[k]))
                for v in truth.vehicles
                for k in [v.index_of(f)]
                if k is not None and v.fully_visible[k] and v.box3d_px[k] is not None
            ]
            boxes = np.array([d.box for d in dets], dtype=np.float64)
            alone = (box_iou(boxes, boxes) > 0).sum(axis=1) == 1  # a blob touching no other blob
            for d, lone in zip(dets, alone, strict=True):
                hit = [h for h, b in rows if box_iou(np.asarray(d.box)[None], b[None])[0, 0] > 0]
                if lone and len(hit) == 1:  # ... and one vehicle only
                    top.append(float(hit[0][:, 1].min() - d.box[1]))
                    bottom.append(float(d.box[3] - hit[0][:, 1].max()))
        f += 1
    cap.release()
    assert len(top) > 100
    return float(np.median(top)), float(np.median(bottom))


def test_outlines_are_inset_by_the_reach_of_the_edges_blur(synth_world) -> None:
    """Blobs reach beyond their vehicle where the blurred edge still differs from the road; `inset_px`
    takes that much off every outline (its tangents are the 3D box's)."""
    out, truth = synth_world
    raw = _reach(MotionDetector(inset_px=0.0), out / "video.mp4", truth)
    inset = _reach(MotionDetector(), out / "video.mp4", truth)
    assert raw[0] > 0.5 and raw[1] > 0.5  # beyond the silhouette, above and below (1.5 px here)
    for r, i in zip(raw, inset, strict=True):
        assert 0.3 <= r - i <= 0.7  # 0.5 px less


def test_synthetic_world_scene(synth_world) -> None:
    """`service.synth`'s steady scene at 960x540: isolated, fully visible vehicles of a measurable size."""
    out, truth = synth_world
    sc = _score_synth(MotionDetector(), out / "video.mp4", truth)
    assert sc.tp + sc.fn > 40
    assert sc.recall >= 0.9, (sc.recall, sc.tp, sc.fn)
    assert sc.precision >= 0.95, (sc.precision, sc.fp)
    err = np.array(sc.box_err)
    # The learnt shadow band hands a blurred edge's faint rim back to the vehicle (MOG2 alone called it
    # shadow and cut dark bodies with it): near boxes are about a pixel larger a side.
    assert np.median(np.abs(err), axis=0).max() <= 3.0


# -- real videos ----------------------------------------------------------------------------------------------


VIDEOS = sorted((DATA / "videos").glob("*")) if (DATA / "videos").is_dir() else []


@pytest.mark.skipif(not VIDEOS, reason=f"no real videos in {DATA / 'videos'}")
@pytest.mark.parametrize("video", VIDEOS, ids=lambda p: p.name)
def test_real_video_smoke(video: Path) -> None:
    cap = cv2.VideoCapture(str(video))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    det = MotionDetector()
    counts = []
    for i in range(int(fps * 4.5)):
        ok, frame = cap.read()
        if not ok:
            break
        dets = det.detect(frame, i / fps)
        h, w = frame.shape[:2]
        if i / fps >= det.warmup_s + 1.0:
            counts.append(len(dets))
            for d in dets:
                assert 0 <= d.box[0] <= d.box[2] <= w and 0 <= d.box[1] <= d.box[3] <= h
                assert (d.box[2] - d.box[0]) * (d.box[3] - d.box[1]) < 0.3 * w * h  # vehicles, not the scene
    cap.release()
    assert len(counts) > 25
    counts_a = np.array(counts)
    assert (counts_a > 0).mean() >= 0.8 and 0.8 <= counts_a.mean() <= 25, (video.name, counts_a.mean())


def test_grey_bodies_darker_than_the_road_are_not_shadow() -> None:
    """Grey vehicles whose faces are darker than the asphalt pass MOG2's per-pixel shadow test (darker, same
    chromaticity); the learnt cast-shadow band (the shadow's one ratio) keeps their bodies in the blob."""
    rng = np.random.default_rng(11)
    greys = [
        ToyVehicle(v.lane_y, v.speed, v.start_s, v.length, v.height, v.depth, (g, g, g))
        for v, g in zip(default_vehicles(8.0, seed=4), rng.integers(40, 90, size=200).tolist(), strict=False)
    ]
    runs = {
        "learnt": MotionDetector(),
        "mog2": MotionDetector(learn_shadows=False),
    }
    scores = {k: Score() for k in runs}
    for frame, t, truths in render_toy_scene(W, H, duration_s=8.0, fps=FPS, seed=4, vehicles=greys):
        tb = np.array([tr.box for tr in truths]).reshape(-1, 4)
        scored = np.array([tr.fully_visible for tr in truths], bool)
        for k, det in runs.items():
            dets = det.detect(frame, t)
            if t >= SCORED_FROM_S:
                score_frame(scores[k], dets, tb, scored)
    learnt, mog2 = scores["learnt"], scores["mog2"]
    assert learnt.tp + learnt.fn > 100
    assert runs["learnt"].shadows.band is not None  # the toy sun's shadow (ratio 0.55) was found
    # Faces whose ratio to the road is the shadow's own (0.55) stay lost: no per-pixel test can tell them.
    assert learnt.recall > mog2.recall + 0.25, (learnt.recall, mog2.recall)
    assert learnt.precision > mog2.precision + 0.25, (learnt.precision, mog2.precision)  # fewer broken blobs
    err = np.abs(np.array(learnt.box_err))
    assert np.median(err, axis=0).max() <= 3.0


def test_smoothing_brings_an_outlines_extremes_back_to_the_object() -> None:
    """The 3D box's tangents touch an outline's most extreme points.  On the pixel outline of a slanted
    rectangle those are the outermost corners of its staircase; along the outline's smoothed course they
    lie nearer the true sides."""
    from service.detect.motion import smooth_closed

    rng = np.random.default_rng(4)
    raw_err, smooth_err = [], []
    for _ in range(20):
        c, ang = rng.uniform(40, 60, 2), rng.uniform(0.1, 1.4)
        half = rng.uniform(8, 20, 2)
        u = np.array([np.cos(ang), np.sin(ang)])
        v = np.array([-u[1], u[0]])
        corners = np.array([c + sa * half[0] * u + sb * half[1] * v for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        mask = np.zeros((100, 100), np.uint8)
        cv2.fillPoly(mask, [np.round(corners * 16).astype(np.int32)], 255, cv2.LINE_8, 4)  # pixel centres inside
        cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        pts = cs[0].reshape(-1, 2).astype(np.float64)
        for normal, side in ((u, half[0]), (-u, half[0]), (v, half[1]), (-v, half[1])):
            true = float(c @ normal) + side  # the side's distance along its outward normal
            raw_err.append(float((pts @ normal).max()) - true)
            smooth_err.append(float((smooth_closed(pts, 1.0) @ normal).max()) - true)
    raw, smooth = np.mean(raw_err), np.mean(smooth_err)
    assert raw > 0.2  # the staircase's corners stick out
    assert abs(smooth) < 0.6 * raw
    # many outlines in one pass: each point the kernel's weighted sum of its own outline's points (wrapping)
    from service.detect.motion import smooth_outlines

    outlines = [pts, pts[::3], pts[:9]]
    w = np.exp(-0.5 * np.arange(-3, 4) ** 2)
    w /= w.sum()
    for got, q in zip(smooth_outlines(outlines, 1.0), outlines, strict=True):
        idx = (np.arange(len(q))[:, None] + np.arange(-3, 4)[None, :]) % len(q)
        assert np.allclose(got, np.einsum("k,nkd->nd", w, q[idx]), atol=1e-9)
    # too short for the kernel, or no smoothing: the outline as it was
    tri = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    assert np.array_equal(smooth_closed(tri, 1.0), tri) and np.array_equal(smooth_closed(pts, 0.0), pts)


def test_inset_moves_every_point_inwards_along_the_outline_normal() -> None:
    from service.detect.motion import inset_outline

    ang = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    circle = np.stack([50.0 + 20.0 * np.cos(ang), 40.0 + 20.0 * np.sin(ang)], axis=1)
    for pts in (circle, circle[::-1]):  # either winding
        got = inset_outline(pts, 0.5)
        assert np.allclose(np.hypot(got[:, 0] - 50.0, got[:, 1] - 40.0), 19.5, atol=1e-3)
    square = np.array(
        [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 5.0], [10.0, 10.0], [5.0, 10.0], [0.0, 10.0], [0.0, 5.0]]
    )
    got = inset_outline(square, 1.0)
    assert np.allclose(got[1::2], [[5.0, 1.0], [9.0, 5.0], [5.0, 9.0], [1.0, 5.0]])  # mid-sides: 1 px in
    assert np.allclose(got[0], [np.sqrt(0.5), np.sqrt(0.5)])  # a corner: 1 px along its bisector
    for same in (square[:2], np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])):  # too few points, no area
        assert np.array_equal(inset_outline(same, 1.0), same)
    assert np.array_equal(inset_outline(square, 0.0), square)
    # along the frame's edge (x = 0, y = 0) a corner's oblique normal never takes a point out of the outline's box
    edge = np.array([[0.0, 0.0], [0.0, 6.0], [1.0, 7.0], [4.0, 4.0], [5.0, 0.0]])
    got = inset_outline(edge, 1.0)
    assert (got >= edge.min(axis=0)).all() and (got <= edge.max(axis=0)).all()


def _faint_scene(n_frames: int, seed: int):  # noqa: ANN202
    """A flat grey road (100, sensor noise half a grey level) and two lanes of sunlit boxes, one at a time per
    lane: lane A's have a bright top (170) over a lower body of 94 (about 0.94 of the road: MOG2 calls it
    shadow, and it is within LIGHTING_TOLERANCE of the unchanged frame), lane B's a bright body with a
    one-pixel rim of 94 (an anti-aliased edge).  Both cast a shadow of ratio 0.55 (the scene's band).
    Yields (frame, t, truth boxes {lane: (x0, y0, x1, y1) or None})."""
    rng = np.random.default_rng(seed)
    w, h = 640, 360
    lanes = {"A": 100, "B": 230}  # top row of the body
    for k in range(n_frames):
        t = k / FPS
        img = np.full((h, w, 3), 100.0)
        truth: dict[str, tuple[int, int, int, int] | None] = {"A": None, "B": None}
        if t >= 3.0:  # after the warm-up: a box every 6.3 s per lane, 6 px a frame
            x = int((t - 3.0) * FPS * 6) % (w + 300) - 150
            x0, x1 = max(x, 0), min(x + 70, w)
            if x1 - x0 >= 70:
                for lane, y0 in lanes.items():
                    img[y0 + 22 : y0 + 30, x0 + 8 : x1 + 8] = 55.0  # cast shadow, below and to the right
                    if lane == "A":
                        img[y0 : y0 + 14, x0:x1] = 170.0
                        img[y0 + 14 : y0 + 22, x0:x1] = 94.0
                        truth["A"] = (x0, y0, x1 - 1, y0 + 21)
                    else:
                        img[y0 - 1 : y0 + 23, x0 - 1 : x1 + 1] = 94.0
                        img[y0 : y0 + 22, x0:x1] = 170.0
                        truth["B"] = (x0, y0, x1 - 1, y0 + 21)
        img += rng.normal(0.0, 0.5, img.shape)
        yield np.clip(img, 0, 255).astype(np.uint8), t, truth


def test_faint_lower_bodies_are_kept_and_one_pixel_rims_are_not() -> None:
    """A grey lower body a few per cent darker than the road passes MOG2's shadow test and sits inside the
    band the lighting rule gives a frame whose brightness changed; with the brightness unchanged it is a
    body, kept where it is at least three pixels across: the box reaches the vehicle's bottom, while a
    one-pixel rim of the same grey (a blurred edge) does not grow the box."""
    det = MotionDetector()
    err: dict[str, list[np.ndarray]] = {"A": [], "B": []}
    for frame, t, truth in _faint_scene(int(14 * FPS), seed=3):
        dets = det.detect(frame, t)
        if t < 8.0 or det.shadows.band is None:
            continue
        for lane, tb in truth.items():
            if tb is None:
                continue
            near = [d for d in dets if abs((d.box[1] + d.box[3]) / 2 - (tb[1] + tb[3]) / 2) < 20]
            if len(near) == 1:
                err[lane].append(near[0].box - np.array(tb, dtype=float))
    assert det.shadows.band is not None and det.shadows.band.lo <= 0.55 < det.shadows.band.hi
    a, b = np.array(err["A"]), np.array(err["B"])
    assert len(a) > 20 and len(b) > 20
    # Lane A: the box bottom is the lower body's, not the bright top's 8 px higher (MOG2's call alone left
    # it 5.7 px short; a pixel or two go where the body meets its shadow, whose penumbra rule takes them).
    assert abs(np.median(a[:, 3])) <= 3.0, np.median(a, axis=0)
    # Lane B: the rim is not the vehicle (each side within a pixel and a half of the body).
    assert np.abs(np.median(b, axis=0)).max() <= 1.5, np.median(b, axis=0)


def _unlit_scene(road: float, noise: float, n_frames: int, seed: int):  # noqa: ANN202
    """A flat road of grey ``road`` (sensor noise ``noise`` grey levels) with no sun (no cast shadows), and
    boxes driving across one at a time: a top brighter than the road (1.8x: lights, a lit roof) over a lower
    body darker than it (0.55-0.9x, shaded across its width, which MOG2 calls shadow).  Yields (frame, t,
    truth box or None)."""
    rng = np.random.default_rng(seed)
    w, h = 640, 360
    for k in range(n_frames):
        t = k / FPS
        img = np.full((h, w, 3), road)
        truth = None
        if t >= 3.0:
            x = int((t - 3.0) * FPS * 6) % (w + 300) - 150
            x0, x1 = max(x, 0), min(x + 70, w)
            if x1 - x0 >= 70:
                img[150:164, x0:x1] = 1.8 * road
                img[164:180, x0:x1] = np.linspace(0.55, 0.9, 70)[None, :, None] * road
                truth = (x0, 150, x1 - 1, 179)
        img += rng.normal(0.0, noise, img.shape)
        yield np.clip(img, 0, 255).astype(np.uint8), t, truth


@pytest.mark.parametrize(("road", "noise", "dark"), [(25.0, 1.5, True), (110.0, 0.5, False)])
def test_in_a_dark_scene_shadow_candidates_are_bodies(road: float, noise: float, dark: bool) -> None:
    """Night: no sun, so no cast shadow; what MOG2 calls shadow is the vehicles' own faces, darker than the
    lit road, and they stay in the blob.  By day with no learnt shadow band (overcast) MOG2's call stands.
    (Night footage is noisy: at 25 grey levels the noise also keeps the ratios from falling into a few
    quantisation levels, which the shadow model would take for a cast shadow's one ratio.)"""
    det = MotionDetector()
    bottoms = []
    for frame, t, truth in _unlit_scene(road, noise, int(16 * FPS), seed=5):
        dets = det.detect(frame, t)
        if truth is not None and t >= 5.0 and len(dets) == 1:
            bottoms.append(dets[0].box[3] - truth[3])
    assert det.shadows.band is None and len(bottoms) > 20
    err = float(np.median(bottoms))
    if dark:
        assert abs(err) <= 1.5, err  # the box reaches the lower body's bottom
    else:
        assert err < -10.0, err  # the lower body (16 px) is MOG2's shadow


def _plain_road(rng: np.random.Generator) -> np.ndarray:
    """A 640x360 grey road with a faint texture, float (the frames add their sensor noise to it)."""
    grey = np.clip(110 + cv2.GaussianBlur(rng.normal(0, 6, (360, 640)), (0, 0), 2.0), 0, 255)
    return np.repeat(grey[..., None], 3, axis=2)


def _dense_lane_frames(seed: int):  # noqa: ANN202
    """640x360 frames of a plain road; during the 2 s warm-up a lane (rows 150-180) is packed with dark
    vehicles of many colours, 40 px long with 30 px gaps at 20 px a frame (each covers a pixel for two frames, the
    lane for 57 % of the time); after it the lane is empty but for one blue vehicle from 2.4 s on."""
    rng = np.random.default_rng(seed)
    road = _plain_road(rng)
    colours = rng.integers(20, 80, (200, 3))
    for i in range(int(4.0 * FPS)):
        t = i / FPS
        frame = road + rng.normal(0, 1.5, road.shape)
        box = None
        if t < 2.0:
            for k in range(200):
                x = 640 - 20 * i + 70 * k - 700
                if -40 < x < 640:
                    frame[150:180, max(x, 0) : max(x + 40, 0)] = colours[k]
        elif t >= 2.4:
            x = int(640 - 12 * (i - int(2.4 * FPS)) - 60)
            frame[152:178, x : x + 60] = (40, 90, 200)
            box = np.array([x, 152, x + 60, 178], float)
        yield np.clip(frame, 0, 255).astype(np.uint8), t, box


def test_a_lane_packed_during_the_warm_up_leaves_no_ghost() -> None:
    """The seed is the empty road where traffic covered it more than half the warm-up with vehicles of many
    colours: a per-pixel median there is a mixture of their colours, a ghost strip that shows as foreground
    once the road is empty and that merges with the next vehicle to pass."""
    det = MotionDetector()
    ghost_frames, boxes = 0, []
    for frame, t, box in _dense_lane_frames(seed=1):
        dets = det.detect(frame, t)
        if t < det.warmup_s:
            continue
        if box is None:
            ghost_frames += bool(dets)
        elif box[0] > 0 and box[2] < 640:
            best = max((float(box_iou(d.box[None], box[None])[0, 0]) for d in dets), default=0.0)
            boxes.append(best)
    assert ghost_frames == 0, f"{ghost_frames} frames of the empty road after the warm-up had detections"
    assert len(boxes) >= 20 and min(boxes) >= 0.8, boxes


def test_seed_is_the_median_where_the_road_shows_most_of_the_time() -> None:
    from service.detect.motion import _median_u8, _seed_u8

    rng = np.random.default_rng(3)
    stack = np.clip(100 + rng.normal(0, 2, (25, 12, 16, 3)), 0, 255).astype(np.uint8)
    stack[:8, :4] = rng.integers(0, 256, (8, 1, 1, 3))  # a third of the time a vehicle: the median holds
    stack[:, 4:8, :8] = 200  # a vehicle that stands all the warm-up is background
    stack[:16, 8:, :8] = rng.integers(0, 70, (16, 1, 1, 3))  # 16 of 25 samples covered by dark vehicles
    seed, med = _seed_u8(stack, 10.0), _median_u8(stack)
    assert np.array_equal(seed[:8], med[:8])
    assert np.all(seed[4:8, :8] == 200)
    assert np.abs(seed[8:, :8].astype(int) - 100).max() <= 3  # the road's cluster, not the median's mixture
    assert np.abs(med[8:, :8].astype(int) - 100).max() > 10  # (which the median is)


def test_sensor_noise_is_measured_on_the_road_not_on_the_traffic() -> None:
    """Rush hour at start-up: vehicles cross 40 % of the frame during the warm-up.  Their differences are
    no sensor noise; read as noise they would set MOG2's variance floor (never unlearnt) far too high."""
    rng = np.random.default_rng(2)
    road = _plain_road(rng)
    colours = rng.integers(20, 240, (400, 3))
    det = MotionDetector()
    for i in range(int(2.2 * FPS)):
        frame = road + rng.normal(0, 1.5, road.shape)
        for lane in range(4):  # four packed lanes, 36 rows each
            for k in range(100):
                x = 640 - 20 * i + 70 * k - 700 - 13 * lane
                if -40 < x < 640:
                    frame[40 + 80 * lane : 76 + 80 * lane, max(x, 0) : max(x + 40, 0)] = colours[100 * lane + k]
        det.detect(np.clip(frame, 0, 255).astype(np.uint8), i / FPS)
    assert 1.0 <= det.noise_sigma <= 2.2, det.noise_sigma  # the frames' noise is 1.5 grey levels
