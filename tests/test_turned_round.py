"""A track whose fixes run against its course has taken over another vehicle (PipelineConfig.reverse_*)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from _edge_camera import FPS, box_corners, edge_calibration, outline_detection, run_states

from service.pipeline import PipelineConfig
from service.types import Detection

T_SWITCH = 3.0
V = 10.0  # m/s, both cars
Route = Callable[[float], np.ndarray | None]  # time -> road position of the one blob (None: none)


def coming_then_going(t: float) -> np.ndarray:
    """Car A comes towards the camera; from `T_SWITCH` the one blob is car B, 2 m behind where A was and
    going away in the next lane: a jump far short of the switch test's 9 m."""
    if t < T_SWITCH:
        return np.array([50.0 - V * t, 0.0])
    return np.array([50.0 - V * T_SWITCH + 2.0 + V * (t - T_SWITCH), 1.2])


class _OneBlob:
    def __init__(self, cal, path: Route) -> None:
        self.cal, self.path = cal, path

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        c = self.path(t)
        return [] if c is None else [outline_detection(box_corners(self.cal, float(c[0]), float(c[1])))]


def _run(config: PipelineConfig, path: Route, seconds: float = 5.0) -> list[dict[int, tuple[float, float]]]:
    """Per frame: reported vehicle id -> (speed km/h, x m)."""
    cal = edge_calibration()
    return [
        {v.id: (v.speed_kmh, v.x_m) for v in st.vehicles}
        for st in run_states(cal, _OneBlob(cal, path), config, int(seconds * FPS))
    ]


def test_a_track_taken_over_by_a_vehicle_going_the_other_way_becomes_a_new_vehicle() -> None:
    k0 = int(T_SWITCH * FPS)
    plain = _run(PipelineConfig(reverse_window_s=0.0), coming_then_going)
    (a_id,) = plain[k0 - 1]
    # Without the rule one id goes on with B, its speed swinging through zero for a second or more.
    assert all(set(s) <= {a_id} for s in plain[k0:]) and a_id in plain[-1]
    assert min(plain[k][a_id][0] for k in range(k0, k0 + 25) if a_id in plain[k]) < 0.5 * V * 3.6
    states = _run(PipelineConfig(), coming_then_going)
    (a_id,) = states[k0 - 1]
    assert states[k0 - 1][a_id][0] == pytest.approx(V * 3.6, abs=1.5)
    # A's id ends within a third of a second; B is a new vehicle, measured right from then on.
    assert all(a_id not in s for s in states[k0 + 8 :])
    (b_id,) = states[-1]
    assert b_id != a_id
    first_b = next(k for k, s in enumerate(states) if b_id in s)
    assert first_b <= k0 + 8
    speeds = [s[b_id][0] for s in states[first_b:]]
    assert np.median(speeds) == pytest.approx(V * 3.6, abs=1.5)
    assert max(abs(v - V * 3.6) for v in speeds[5:]) < 5.0


def test_a_vehicle_braking_to_a_stop_keeps_its_id() -> None:
    """Stopping is no turning round: the fixes of a standing vehicle never run against its course at speed."""

    def brake(t: float) -> np.ndarray:
        tb, a = 2.0, 6.0  # m/s^2, an emergency stop
        if t < tb:
            return np.array([50.0 - V * t, 0.0])
        s = min(t - tb, V / a)
        return np.array([50.0 - V * tb - V * s + 0.5 * a * s * s, 0.0])

    states = _run(PipelineConfig(), brake, seconds=6.0)
    ids = set().union(*states)
    assert len(ids) == 1
    (vid,) = ids
    assert states[-1][vid][0] < 3.0


def test_one_fix_thrown_back_is_no_turn() -> None:
    """A single fix metres behind (a box grown onto the car behind) is one step of the window, not its
    slope: the vehicle keeps its id."""
    k0 = int(T_SWITCH * FPS)

    def glitch(t: float) -> np.ndarray:
        c = np.array([50.0 - V * t, 0.0])
        return c + [6.0, 0.0] if int(round(t * FPS)) == k0 else c

    states = _run(PipelineConfig(), glitch)
    assert len(set().union(*states)) == 1


def test_turned_round_rule_checks_nothing_on_standing_or_young_tracks() -> None:
    """A vehicle that appears and crawls (under the rule's speed) keeps its one id whatever its fixes do."""

    def crawl(t: float) -> np.ndarray:
        k = int(round(t * FPS))
        return np.array([30.0 + 0.3 * np.sin(k), 0.0])  # standing, its fixes jittering by 0.3 m

    states = _run(PipelineConfig(), crawl, seconds=3.0)
    assert len(set().union(*states)) == 1


def going_lost_then_coming(t_lost: float) -> Route:
    """Car A goes away at 20 m/s until ``t_lost``; its blob is gone for 0.4 s; then the one blob is car B,
    3 m behind where A is due and 3.5 m across, coming at 20 m/s: within the switch test's 9 m."""
    v, gap = 20.0, 0.4

    def path(t: float) -> np.ndarray | None:
        if t < t_lost:
            return np.array([15.0 + v * t, 0.0])
        if t < t_lost + gap:
            return None
        return np.array([15.0 + v * (t_lost + gap) - 3.0 - v * (t - t_lost - gap), 3.5])

    return path


# Far away the steps of the fixes are too noisy for the step test; here it is made blind instead.
BLIND_STEPS = {"reverse_sigmas": 1e9}


def test_a_track_that_kept_a_course_and_turns_round_with_the_kinematics_becomes_a_new_vehicle() -> None:
    path = going_lost_then_coming(2.0)
    k0 = int(2.4 * FPS)
    plain = _run(PipelineConfig(reverse_course_s=0.0, **BLIND_STEPS), path, seconds=5.0)
    (a_id,) = plain[k0 - 12]
    # Without the rule A's id goes on with B to the end, its speed swinging down through 23 km/h.
    assert all(set(s) <= {a_id} for s in plain[k0:]) and a_id in plain[-1]
    assert min(plain[k][a_id][0] for k in range(k0, k0 + 40) if a_id in plain[k]) < 30.0
    states = _run(PipelineConfig(**BLIND_STEPS), path, seconds=5.0)
    assert set(states[k0 - 12]) == {a_id}
    # With it A's id ends once its velocity runs against its course at 5 m/s (1.3 s after B came here),
    # and B goes on as a new vehicle at its own speed.
    (b_id,) = states[-1]
    assert b_id != a_id and all(a_id not in s for s in states[k0 + 40 :])
    assert np.median([s[b_id][0] for s in states if b_id in s]) == pytest.approx(72.0, abs=2.0)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("reverse_window_s", -0.1, "reverse_window_s must be a number of seconds >= 0"),
        ("reverse_window_s", float("nan"), "reverse_window_s must be a number of seconds >= 0"),
        ("reverse_min_fixes", 2, "reverse_min_fixes must be an integer >= 3"),
        ("reverse_min_speed_mps", 0.0, "reverse_min_speed_mps must be a number > 0"),
        ("reverse_sigmas", -1.0, "reverse_sigmas must be a number > 0"),
        ("reverse_course_s", -1.0, "reverse_course_s must be a number of seconds >= 0"),
        ("reverse_course_s", float("inf"), "reverse_course_s must be a number of seconds >= 0"),
    ],
)
def test_bad_turned_round_settings_are_refused(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PipelineConfig(**{field: value})
