"""Vehicles joined by thin strips in the motion mask: the blob is cut into its bodies, which carry tracks on
but start none."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.detect.motion import MotionDetector, compact_parts
from service.tracking import Tracker, TrackerConfig
from service.types import Detection


def _mask(shape: tuple[int, int], rects: list[tuple[int, int, int, int]], strips: list[np.ndarray]) -> np.ndarray:
    """A uint8 mask with filled rectangles (x1, y1, x2, y2, inclusive) and polyline strips ((K, 2), 4 px)."""
    m = np.zeros(shape, np.uint8)
    for x1, y1, x2, y2 in rects:
        m[y1 : y2 + 1, x1 : x2 + 1] = 255
    for s in strips:
        cv2.polylines(m, [s.astype(np.int32)], False, 255, thickness=4)
    return m


def _solidity(m: np.ndarray) -> float:
    cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    c = max(cs, key=cv2.contourArea)
    return float(cv2.contourArea(c) / cv2.contourArea(cv2.convexHull(c)))


def _boxes(parts: list[np.ndarray]) -> list[tuple[int, int, int, int]]:
    return sorted(
        (int(x), int(y), int(x + w - 1), int(y + h - 1)) for x, y, w, h in (cv2.boundingRect(p) for p in parts)
    )


CAR_A = (10, 60, 49, 89)  # 40 x 30
CAR_B = (90, 10, 119, 33)  # 30 x 24
# A strip from A's top right corner up and over to B's left side: the union is ragged (an L of two bodies).
STRIP = np.array([[45, 62], [70, 62], [70, 20], [92, 20]])


def test_two_bodies_joined_by_a_strip_come_apart_whole():
    blob = _mask((100, 130), [CAR_A, CAR_B], [STRIP])
    assert _solidity(blob) < 0.6  # the detector's shape test would drop the whole blob
    parts = compact_parts(blob, min_solidity=0.6, min_extent=0.3, min_area=50)
    assert len(parts) == 2
    (a, b) = _boxes(parts)
    # Each body whole (its corners restored after the opening rounded them off), plus at most a stub of strip.
    for got, want in ((a, CAR_A), (b, CAR_B)):
        assert got[0] <= want[0] and got[1] <= want[1] and got[2] >= want[2] and got[3] >= want[3]
        assert max(want[0] - got[0], want[1] - got[1], got[2] - want[2], got[3] - want[3]) <= 4
    for p, want in zip(sorted(parts, key=lambda p: cv2.boundingRect(p)[0]), (CAR_A, CAR_B), strict=True):
        area = (want[2] - want[0] + 1) * (want[3] - want[1] + 1)
        filled = np.zeros_like(blob)
        cv2.drawContours(filled, [p], -1, 255, -1)
        inside = filled[want[1] : want[3] + 1, want[0] : want[2] + 1]
        assert cv2.countNonZero(inside) >= 0.98 * area


def test_a_body_with_a_trail_keeps_the_body_and_a_strip_alone_is_nothing():
    trail = np.array([[49, 75], [90, 75], [90, 20], [125, 20]])
    parts = compact_parts(_mask((100, 130), [CAR_A], [trail]), 0.6, 0.3, 50)
    [box] = _boxes(parts)
    assert box[0] <= CAR_A[0] and box[1] <= CAR_A[1] and box[3] >= CAR_A[3]
    assert box[2] - CAR_A[2] <= 4  # the trail goes but for a stub
    assert compact_parts(_mask((100, 130), [], [STRIP]), 0.6, 0.3, 50) == []


def _frames(rng: np.random.Generator, rects: list[tuple[int, int, int, int]], strips: list[np.ndarray]) -> np.ndarray:
    """A 640 x 360 grey road with sensor noise and blue vehicles (and strips of their colour)."""
    f = np.full((360, 640, 3), 120, np.uint8)
    m = _mask((360, 640), rects, strips)
    f[m > 0] = (200, 60, 40)
    return np.clip(f + rng.normal(0.0, 2.0, f.shape), 0, 255).astype(np.uint8)


def _detect_after_warmup(det: MotionDetector, rects, strips) -> list[Detection]:
    rng = np.random.default_rng(5)
    t = 0.0
    for _ in range(60):  # 2.4 s of empty road: the warm-up seeds the background
        det.detect(_frames(rng, [], []), t)
        t += 0.04
    return det.detect(_frames(rng, rects, strips), t)


def test_the_detector_reports_the_bodies_of_a_ragged_blob_with_the_part_score():
    shift = np.array([200, 150])
    rects = [tuple(int(v) for v in np.add(r, np.tile(shift, 2))) for r in (CAR_A, CAR_B)]
    det = MotionDetector(part_score=0.3)
    dets = _detect_after_warmup(det, rects, [STRIP + shift])
    assert sorted(round(d.score, 6) for d in dets) == [0.3, 0.3]
    got = sorted(np.round([d.box for d in dets]).astype(int).tolist())
    for g, want in zip(got, sorted(rects), strict=True):
        assert np.abs(np.subtract(g, want)).max() <= 5
    # A blob that passes the shape tests keeps its solidity as its score.
    [solid] = _detect_after_warmup(MotionDetector(part_score=0.3), rects[:1], [])
    assert solid.score > 0.9
    with pytest.raises(ValueError, match="part_score"):
        MotionDetector(part_score=1.5)


def _det(box, score: float) -> Detection:
    return Detection(box=np.asarray(box, dtype=float), score=score, cls="car")


def test_a_part_carries_a_track_on_but_starts_none():
    """The tracker's second pass (ByteTrack's): a low-score detection continues a track seen last frame, and
    no track begins from one."""
    tr = Tracker(TrackerConfig())
    box = np.array([100.0, 100.0, 160.0, 140.0])
    for k in range(4):
        tracks = tr.update([_det(box + [3 * k, 0, 3 * k, 0], 0.95)], t=0.04 * k)
    [track] = tracks
    for k in range(4, 10):
        # the vehicle, now a part of a ragged blob, and a second part where no track was
        tracks = tr.update([_det(box + [3 * k, 0, 3 * k, 0], 0.3), _det([400, 300, 450, 340], 0.3)], t=0.04 * k)
    assert [t.id for t in tracks] == [track.id]
    assert all(t.confirmed for t in tracks) and len(tr.live_tracks()) == 1
