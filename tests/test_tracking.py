"""Tracker: ids stay with their vehicles, tracks are born and die as configured."""

from __future__ import annotations

import numpy as np
import pytest

from service.tracking import Tracker, TrackerConfig, box_histogram, iou_matrix
from service.types import Detection


def det(cx: float, cy: float, w: float = 80.0, h: float = 60.0, score: float = 0.9, cls: str = "car") -> Detection:
    box = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    return Detection(box=box, score=score, cls=cls, contour=box.reshape(2, 2).copy())


def ids_by_det(tracks) -> dict[int, int]:
    """Map detection index -> track id for the tracks matched this frame."""
    return {tr.extra["det_index"]: tr.id for tr in tracks if tr.time_since_update == 0}


def test_iou_matrix_exact() -> None:
    a = np.array([[0, 0, 10, 10], [0, 0, 2, 2]], float)
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]], float)
    m = iou_matrix(a, b)
    assert m.shape == (2, 3)
    np.testing.assert_allclose(m[0], [50 / 150, 0.0, 1.0])
    np.testing.assert_allclose(m[1], [0.0, 0.0, 4 / 100])
    assert iou_matrix(np.zeros((0, 4)), b).shape == (0, 3)


def test_constant_velocity_boxes_keep_ids() -> None:
    rng = np.random.default_rng(1)
    start = np.array([[100, 100], [400, 150], [700, 300], [200, 600], [900, 800]], float)
    vel = np.array([[6, 1], [-4, 3], [5, -2], [8, 0], [-7, -1]], float)
    tr = Tracker(TrackerConfig(min_hits=3))
    seen: dict[int, int] = {}
    for f in range(60):
        p = start + vel * f + rng.normal(0, 0.5, start.shape)
        tracks = tr.update([det(*q) for q in p], t=f / 25)
        if f < 2:
            assert tracks == []  # not confirmed yet
            continue
        assert len(tracks) == 5
        for di, tid in ids_by_det(tracks).items():
            assert seen.setdefault(di, tid) == tid
        for trk in tracks:  # the filtered box follows its detection
            cx = (trk.box[0] + trk.box[2]) / 2
            assert abs(cx - p[trk.extra["det_index"], 0]) < 3.0
    assert len(set(seen.values())) == 5


def test_crossing_boxes_keep_ids() -> None:
    # Two vehicles on nearly the same image row pass through each other (overtaking in depth).
    tr = Tracker()
    first: dict[int, int] = {}
    for f in range(50):
        a = det(100 + 12 * f, 300, w=90, h=70)
        b = det(700 - 12 * f, 310, w=90, h=70)
        tracks = tr.update([a, b], t=f / 25)
        m = ids_by_det(tracks)
        if f == 5:
            first = dict(m)
            assert len(first) == 2
        if f > 5:
            assert m == first, f"ids swapped at frame {f}"


def test_overtaking_boxes_keep_ids() -> None:
    # Same direction, different speeds and sizes: the faster (nearer, bigger) box slides over the
    # slower one for many frames.
    tr = Tracker()
    first: dict[int, int] = {}
    for f in range(60):
        a = det(100 + 10 * f, 320, w=120, h=90)
        b = det(300 + 4 * f, 300, w=70, h=50)
        tracks = tr.update([a, b], t=f / 25)
        m = ids_by_det(tracks)
        if f == 5:
            first = dict(m)
            assert len(first) == 2
        if f > 5:
            assert m == first, f"ids swapped at frame {f}"


def test_three_frame_gap_keeps_id_and_coasting_is_reported_when_asked() -> None:
    for coast in (0, 3):
        tr = Tracker(TrackerConfig(report_coasting=coast))
        tid = None
        for f in range(30):
            gap = 10 <= f < 13
            tracks = tr.update([] if gap else [det(100 + 10 * f, 200)], t=f / 25)
            if f == 9:
                (trk,) = tracks
                tid = trk.id
            if gap:
                if coast == 0:
                    assert tracks == []
                else:
                    (trk,) = tracks
                    assert trk.id == tid and trk.time_since_update == f - 9 and trk.contour is None
                    # Coasting box is the motion prediction, not the last box.
                    assert abs((trk.box[0] + trk.box[2]) / 2 - (100 + 10 * f)) < 3.0
            if f >= 13:
                (trk,) = tracks
                assert trk.id == tid and trk.time_since_update == 0 and trk.contour is not None


def test_new_tracks_need_min_hits_and_single_false_detection_is_never_reported() -> None:
    tr = Tracker(TrackerConfig(min_hits=4))
    for f in range(8):
        dets = [det(300 + 5 * f, 300)]
        if f == 2:
            dets.append(det(900, 700))  # a one-frame false alarm
        tracks = tr.update(dets, t=f / 25)
        assert len(tracks) == (1 if f >= 3 else 0)
        assert all(t.hits >= 4 and t.confirmed for t in tracks)
    assert len(tr.live_tracks()) == 1  # the false alarm died tentative


def test_dead_tracks_expire_and_a_return_gets_a_new_id() -> None:
    cfg = TrackerConfig(max_age=5)
    tr = Tracker(cfg)
    for f in range(10):
        tracks = tr.update([det(500, 500)], t=f / 25)
    old = tracks[0].id
    for f in range(10, 10 + cfg.max_age):
        tr.update([], t=f / 25)
        assert len(tr.live_tracks()) == 1  # still coasting
        assert tr.removed_ids == []
    tr.update([], t=(10 + cfg.max_age) / 25)
    assert tr.live_tracks() == []
    assert tr.removed_ids == [old]
    f0 = 11 + cfg.max_age
    for f in range(f0, f0 + 3):
        tracks = tr.update([det(500, 500)], t=f / 25)
    assert tracks[0].id != old


def test_low_score_second_pass_recovers_the_track() -> None:
    def run(cfg: TrackerConfig) -> list:
        tr = Tracker(cfg)
        out = []
        for f in range(20):
            score = 0.3 if 8 <= f < 14 else 0.9  # partly occluded: weak detections
            out.append(tr.update([det(100 + 8 * f, 400, score=score)], t=f / 25))
        return out

    frames = run(TrackerConfig(high_score=0.5, low_score=0.1))
    ids = {t.id for fr in frames[3:] for t in fr}
    assert len(ids) == 1
    assert all(len(fr) == 1 and fr[0].time_since_update == 0 for fr in frames[8:14])
    assert frames[10][0].score == pytest.approx(0.3)
    # Without the second pass those frames are misses (the track coasts).
    frames = run(TrackerConfig(high_score=0.5, low_score=0.5))
    assert all(fr == [] for fr in frames[8:14])


def test_low_score_detections_do_not_start_tracks() -> None:
    tr = Tracker()
    for f in range(10):
        assert tr.update([det(100, 100, score=0.3)], t=f / 25) == []
    assert tr.live_tracks() == []


def test_dropped_frames_with_timestamps_keep_a_fast_vehicle() -> None:
    # 40 px a frame with an 80 px box: a dropped frame is an 80 px jump (IoU 0 with the old box);
    # the timestamp tells the filter to predict two steps.
    tr = Tracker()
    ids = set()
    for f in range(30):
        if f in (12, 19, 20):
            continue
        tracks = tr.update([det(100 + 40 * f, 300)], t=f / 25)
        ids |= {t.id for t in tracks}
        if f > 3:
            assert len(tracks) == 1
    assert len(ids) == 1


def test_class_is_the_majority_vote_and_contour_is_passed_through() -> None:
    tr = Tracker()
    for f in range(9):
        d = det(200 + 4 * f, 200, cls="truck" if f == 4 else "car")
        tracks = tr.update([d], t=f / 25)
    (trk,) = tracks
    assert trk.cls == "car"
    assert trk.contour is d.contour


def test_appearance_cue_prefers_the_same_colour() -> None:
    frame = np.zeros((400, 800, 3), np.uint8)
    frame[:, :400] = (0, 0, 255)  # red half
    frame[:, 400:] = (255, 0, 0)  # blue half
    hr = box_histogram(frame, np.array([100, 100, 200, 200.0]))
    hb = box_histogram(frame, np.array([500, 100, 600, 200.0]))
    assert hr.sum() == pytest.approx(1.0) and hb.sum() == pytest.approx(1.0)
    assert float(np.sqrt(hr * hb).sum()) < 0.01  # disjoint colours

    for red_left in (True, False):
        tr = Tracker(TrackerConfig(appearance_weight=0.5, min_hits=1))
        img = frame.copy()
        tr.update([det(360, 200, w=60, h=60)], t=0.0, frame=img)  # red patch (x 330..390)
        # Next frame: two equally overlapping candidates, one red, one blue.
        img2 = np.zeros_like(frame)
        red_x, blue_x = (345, 375) if red_left else (375, 345)
        img2[:, :] = (255, 0, 0)
        img2[170:230, red_x - 30 : red_x + 30] = (0, 0, 255)
        img2[170:230, blue_x - 30 : blue_x + 30] = (255, 0, 0)
        dets = [det(red_x, 200, w=60, h=60), det(blue_x, 200, w=60, h=60)]
        tracks = tr.update(dets, t=0.04, frame=img2)
        matched = [t for t in tracks if t.time_since_update == 0 and t.hits == 2]
        assert len(matched) == 1 and matched[0].extra["det_index"] == 0


def test_bad_input_errors() -> None:
    tr = Tracker()
    with pytest.raises(TypeError, match="list of Detection"):
        tr.update(det(1, 1))
    with pytest.raises(TypeError, match="expected a Detection"):
        tr.update([np.array([0, 0, 1, 1])])
    with pytest.raises(ValueError, match="x2 > x1"):
        tr.update([Detection(box=np.array([10, 10, 5, 20.0]), score=0.9, cls="car")])
    with pytest.raises(ValueError, match="4 finite numbers"):
        tr.update([Detection(box=np.array([0, 0, np.nan, 20.0]), score=0.9, cls="car")])
    with pytest.raises(ValueError, match="4 finite numbers"):
        tr.update([Detection(box=np.array([0, 0, 20.0]), score=0.9, cls="car")])
    with pytest.raises(ValueError, match="score must be finite"):
        tr.update([Detection(box=np.array([0, 0, 10, 10.0]), score=float("nan"), cls="car")])
    tr.update([], t=1.0)
    with pytest.raises(ValueError, match="timestamps must increase"):
        tr.update([], t=1.0)
    with pytest.raises(ValueError, match="on every frame or on none"):
        tr.update([])
    with pytest.raises(ValueError, match="low_score <= high_score"):
        TrackerConfig(low_score=0.6, high_score=0.5)
    with pytest.raises(ValueError, match="min_hits"):
        TrackerConfig(min_hits=0)
    with pytest.raises(ValueError, match="report_coasting"):
        TrackerConfig(report_coasting=50, max_age=10)


def test_batched_filters_follow_filterpy_step_by_step() -> None:
    # The tracker predicts and corrects all its filterpy filters in one batch; each must end up
    # where filterpy's own predict(F, Q) / update(z, R) would have put it.
    from filterpy.kalman import KalmanFilter

    c = TrackerConfig(min_hits=1)
    tr = Tracker(c)
    rng = np.random.default_rng(4)
    start = np.array([[200.0, 300.0], [600.0, 320.0], [900.0, 500.0]])
    ref: dict[int, KalmanFilter] = {}
    for f in range(25):
        p = start + np.array([[5.0, 1.0], [-3.0, 2.0], [4.0, -1.0]]) * f + rng.normal(0, 1.0, start.shape)
        dets = [det(*q, w=80 + f, h=60 + f / 2) for k, q in enumerate(p) if not (k == 1 and 8 <= f < 11)]
        for kf in ref.values():  # the reference: one filterpy filter per track, driven the tracker's way
            kf.predict(
                F=np.block([[np.eye(4), np.eye(4)], [np.zeros((4, 4)), np.eye(4)]]),
                Q=tr._Q_unit * max(float(kf.x[3]), 1.0) ** 2,
            )
        tracks = tr.update(dets, t=f / 25)
        for t in tracks:
            d = t.extra["det_index"]
            if t.id not in ref:
                ref[t.id] = KalmanFilter(dim_x=8, dim_z=4)
                ref[t.id].H = np.eye(4, 8)
                ref[t.id].x = np.r_[
                    (dets[d].box[:2] + dets[d].box[2:]) / 2, dets[d].box[2:] - dets[d].box[:2], np.zeros(4)
                ]
                ref[t.id].P = tr._tracks[[s.id for s in tr._tracks].index(t.id)].kf.P.copy()
            elif d is not None:
                b = dets[d].box
                z = np.r_[(b[:2] + b[2:]) / 2, b[2:] - b[:2]]
                ref[t.id].update(z, R=tr._R_unit * z[3] ** 2)
        for s in tr._tracks:
            np.testing.assert_allclose(s.kf.x, ref[s.id].x, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(s.kf.P, ref[s.id].P, rtol=1e-10, atol=1e-9)
    assert len(ref) == 3
