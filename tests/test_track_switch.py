"""An image track that goes on with another vehicle gets a new id (PipelineConfig.switch_*)."""

from __future__ import annotations

import numpy as np
import pytest
from _edge_camera import FPS, box_corners, edge_calibration, outline_detection, run_states

from service.pipeline import PipelineConfig
from service.tracking import Tracker
from service.types import Detection

T_SWITCH = 3.0
KMH_A, KMH_B = 8.0 * 3.6, 16.0 * 3.6


def _car(cal, centre: np.ndarray) -> Detection:
    """The detection of a 4.5 x 1.8 x 1.5 m box standing at road position ``centre``."""
    return outline_detection(box_corners(cal, float(centre[0]), float(centre[1])))


class _HandoverCamera:
    """Car A at 8 m/s going away; from ``T_SWITCH`` on (or only in frames ``only``) the one blob the
    detector sees is car B instead, 11 m further along the lane at 16 m/s: far away their boxes overlap
    enough in the image for the tracker to hand A's track on to B."""

    def __init__(self, cal, only: set[int] | None = None) -> None:
        self.cal = cal
        self.only = only

    def b_shown(self, k: int) -> bool:
        return k in self.only if self.only is not None else k / FPS >= T_SWITCH

    @staticmethod
    def car_a(t: float) -> np.ndarray:
        return np.array([40.0 + 8.0 * t, 0.0])

    @staticmethod
    def car_b(t: float) -> np.ndarray:
        return np.array([40.0 + 8.0 * T_SWITCH + 11.0 + 16.0 * (t - T_SWITCH), 0.0])

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        k = int(round(t * FPS))
        return [_car(self.cal, self.car_b(t) if self.b_shown(k) else self.car_a(t))]


def _run(config: PipelineConfig, only: set[int] | None = None, seconds: float = 5.0) -> list[dict[int, float]]:
    """Per frame: reported vehicle id -> speed (km/h)."""
    cal = edge_calibration()
    return [
        {v.id: v.speed_kmh for v in st.vehicles}
        for st in run_states(cal, _HandoverCamera(cal, only), config, int(seconds * FPS))
    ]


def test_a_track_handed_on_to_another_vehicle_becomes_a_new_vehicle() -> None:
    k0 = int(T_SWITCH * FPS)
    # Without the rule the tracker's one id goes on with B (the scene is a real handover) ...
    plain = _run(PipelineConfig(switch_min_jump_m=0.0))
    (a_id,) = plain[k0 - 1]
    assert all(set(s) <= {a_id} for s in plain[k0:]) and a_id in plain[-1]
    # ... reporting a speed that is neither car's for a while after the handover.
    assert abs(plain[k0 + 10][a_id] - KMH_B) > 5.0
    states = _run(PipelineConfig())
    (a_id,) = states[k0 - 1]
    assert abs(states[k0 - 1][a_id] - KMH_A) < 1.5
    # A's identity ends with A's fixes; B is a new vehicle from its second fix, and measured right.
    assert all(a_id not in s for s in states[k0 + 2 :])
    (b_id,) = states[-1]
    assert b_id != a_id
    first_b = next(k for k, s in enumerate(states) if b_id in s)
    assert first_b <= k0 + 4
    assert np.median([s[b_id] for s in states[k0 + 15 :]]) == pytest.approx(KMH_B, abs=1.5)


class _BackCamera(_HandoverCamera):
    """The handover, then A seen again beside B 0.4 s later (a blob that had hidden it came apart)."""

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        shown = super().detect(frame, t)
        if int(round(t * FPS)) >= int(T_SWITCH * FPS) + 10:
            shown.append(_car(self.cal, self.car_a(t)))
        return shown


def test_the_vehicle_a_switched_track_left_keeps_its_id_when_it_is_seen_again() -> None:
    cal = edge_calibration()
    states = [
        {v.id: (v.x_m, v.speed_kmh) for v in st.vehicles}
        for st in run_states(cal, _BackCamera(cal), PipelineConfig(), 125)
    ]
    k0 = int(T_SWITCH * FPS)
    (a_id,) = states[k0 - 1]
    # A, seen again, goes on as the vehicle it was, with its course (its speed right at once); B is another.
    end = states[-1]
    assert len(end) == 2 and a_id in end
    assert abs(end[a_id][0] - _BackCamera.car_a(124 / FPS)[0]) < 0.5
    back = next(k for k in range(k0 + 10, len(states)) if a_id in states[k])
    assert back <= k0 + 14 and all(abs(s[a_id][1] - KMH_A) < 1.5 for s in states[back:])
    (b_id,) = set(end) - {a_id}
    assert abs(end[b_id][1] - KMH_B) < 1.5


def test_one_far_fix_is_an_outlier_not_a_new_vehicle() -> None:
    k0 = int(T_SWITCH * FPS)
    states = _run(PipelineConfig(), only={k0})
    (a_id,) = states[k0 - 1]
    assert all(set(s) == {a_id} for s in states[k0 - 1 :])
    # The far fix was held back, then dropped: A's speed never saw it.
    assert max(abs(s[a_id] - KMH_A) for s in states[k0 - 1 :]) < 1.5


def test_tracker_split_gives_the_live_track_a_new_id() -> None:
    tr = Tracker()
    det = [Detection(box=np.array([100.0, 100.0, 160.0, 140.0]), score=0.9, cls="car")]
    for k in range(5):
        out = tr.update(det, k / FPS)
    (track,) = out  # confirmed by now
    new = tr.split(track.id)
    assert new > track.id
    (again,) = tr.update(det, 5 / FPS)
    assert again.id == new and again.hits == track.hits + 1  # the same image track, a new identity
    with pytest.raises(KeyError, match="no live track"):
        tr.split(track.id)


class _GapCamera(_HandoverCamera):
    """The handover, with the detector blind for 0.6 s right after B's first blob."""

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        k0 = int(T_SWITCH * FPS)
        return [] if k0 + 1 <= int(round(t * FPS)) <= k0 + 15 else super().detect(frame, t)


def test_a_far_fix_held_too_long_starts_no_course() -> None:
    """B's first fix, 0.6 s before the next, is stale by then: with the default `switch_hold_s` the split
    waits for a second fresh fix; were it kept, the split would come one frame earlier."""
    cal = edge_calibration()

    def first_new_id(cfg: PipelineConfig) -> int:
        for k, st in enumerate(run_states(cal, _GapCamera(cal), cfg, int(5.0 * FPS))):
            if {v.id for v in st.vehicles} - {1}:
                return k
        raise AssertionError("no new vehicle")

    assert first_new_id(PipelineConfig()) == first_new_id(PipelineConfig(switch_hold_s=10.0)) + 1


class _StaleCamera:
    """Car A, seen for 8 frames going away at 20 m/s, then the detector is blind for 26 frames (1.04 s); the
    image track, coasting, then meets car B, 12 m short of where A is due and coming the other way."""

    SEEN, GAP = 8, 26

    def __init__(self, cal) -> None:
        self.cal = cal

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        k = int(round(t * FPS))
        if self.SEEN <= k < self.SEEN + self.GAP:
            return []
        t_b = (self.SEEN + self.GAP) / FPS
        centre = np.array([60.0 + 20.0 * t, 0.0]) if k < self.SEEN else np.array([48.0 + 40.0 * t_b - 20.0 * t, 0.0])
        return [_car(self.cal, centre)]


def test_after_a_long_coast_a_far_fix_is_another_vehicle_whatever_the_spread() -> None:
    """A young track's course, run on for a second unseen, is spread over metres: B's fixes lie within its
    5 sigmas, so without `switch_stale_s` A's id goes on with B and its speed swings through zero (or, with
    the course rule, `reverse_course_s`, until its velocity has turned round: that one is off here)."""
    cal = edge_calibration()

    def run(cfg: PipelineConfig) -> list[dict[int, float]]:
        n = _StaleCamera.SEEN + _StaleCamera.GAP + 30
        return [{v.id: v.speed_kmh for v in st.vehicles} for st in run_states(cal, _StaleCamera(cal), cfg, n)]

    back = _StaleCamera.SEEN + _StaleCamera.GAP
    plain = run(PipelineConfig(switch_stale_s=0.0, reverse_course_s=0.0))
    (a_id,) = plain[_StaleCamera.SEEN - 1]
    assert all(set(s) == {a_id} for s in plain[back:])
    assert min(s[a_id] for s in plain[back:]) < 20.0  # (B drives at 72 km/h)
    states = run(PipelineConfig())
    assert all(a_id not in s for s in states[back + 2 :])
    (b_id,) = states[-1]
    assert max(abs(s[b_id] - 72.0) for s in states[back + 2 :] if b_id in s) < 2.0
