"""A standing vehicle faces the way it came (RoadKinematics remembers its direction of travel): a car that runs
up behind it is a rear-end conflict whichever way the camera sees the lane, not a head-on one."""

from __future__ import annotations

import numpy as np
import pytest

from service.danger_config import DangerConfig
from service.events import EventEngine
from service.kinematics import KinematicsConfig, RoadKinematics
from service.safety import VehicleBatch, batch_from_state, conflict_type, headings, pair_measures

FPS = 25.0
RECT = np.array([[2.25, 0.9], [-2.25, 0.9], [-2.25, -0.9], [2.25, -0.9]])  # 4.5 x 1.8 m about its centre


def _scene(direction: float) -> tuple[RoadKinematics, list[VehicleBatch]]:
    """Along x (``direction`` +1 or -1): a car drives at 15 m/s and brakes at 6 m/s² to stand at x = 60 m
    from 2 s on; a second comes up behind it at 10 m/s.  Exact fixes from -1 s, one batch a frame from 0 s."""
    kin = RoadKinematics(KinematicsConfig())
    batches = []
    for k in range(int(-1.0 * FPS), int(4.0 * FPS)):
        t = k / FPS
        tau = max(2.0 - t, 0.0)  # time left to the stop
        lead = 60.0 - (3.0 * tau**2 if tau <= 2.5 else 18.75 + 15.0 * (tau - 2.5))
        follow = 15.0 + 10.0 * t
        xs = np.array([lead, follow]) * direction
        kin.update(np.array([1, 2]), t, np.column_stack([xs, np.zeros(2)]))
        if k >= 0:
            batches.append(
                batch_from_state(kin, np.array([1, 2]), np.stack([RECT, RECT]), ["car", "car"], [0.12, 0.24])
            )
    return kin, batches


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_a_standing_car_keeps_the_direction_it_came_from(direction: float) -> None:
    _, batches = _scene(direction)
    last = batches[-1]
    assert last.speed[0] < 0.2  # (the leader stands)
    np.testing.assert_allclose(last.travel[0], [direction, 0.0], atol=1e-3)
    np.testing.assert_allclose(headings(last)[0], [direction, 0.0], atol=1e-3)
    pm = pair_measures(last)
    assert pm.angle[0, 1] < 5.0  # the follower and the car it runs up to face the same way ...
    assert conflict_type(pm.angle[0, 1]) == conflict_type(0.0)  # ... a rear-end, not a crossing
    assert np.isfinite(pm.ttc[0, 1]) and pm.closing[0, 1] > 9.0


def test_without_a_known_direction_a_standing_car_takes_its_footprint_axis() -> None:
    _, batches = _scene(-1.0)
    b = batches[-1]
    unknown = VehicleBatch(
        ids=b.ids, cls=b.cls, pos=b.pos, vel=b.vel, acc=b.acc, speed=b.speed, footprint=b.footprint,
        pred_mean=b.pred_mean, pred_cov=b.pred_cov, horizons=b.horizons, n_obs=b.n_obs,
    )  # fmt: skip
    np.testing.assert_array_equal(unknown.travel, np.zeros((2, 2)))
    np.testing.assert_allclose(headings(unknown)[0], [1.0, 0.0], atol=1e-9)  # towards +x: it cannot know
    with pytest.raises(ValueError, match="travel"):
        VehicleBatch(**{**{k: getattr(b, k) for k in ("ids", "cls", "pos", "vel", "acc", "speed")},
                        "footprint": b.footprint, "pred_mean": b.pred_mean, "pred_cov": b.pred_cov,
                        "horizons": b.horizons, "n_obs": b.n_obs, "travel": np.zeros((3, 2))})  # fmt: skip


def test_a_car_running_up_to_a_standing_one_in_a_coming_lane_raises_a_rear_end_conflict() -> None:
    cfg = DangerConfig()
    for direction in (1.0, -1.0):
        _, batches = _scene(direction)
        engine = EventEngine(cfg)
        # (while it stands: just after the stop the filter's velocity still swings through zero)
        alerts = [
            a
            for k, b in enumerate(batches)
            for a in engine.step(k, k / FPS, b)
            if a.type == "conflict" and b.speed[0] < 0.5
        ]
        assert alerts, direction
        assert all(a.measures["angle_deg"] < 5.0 for a in alerts), direction
        assert conflict_type(alerts[0].measures["angle_deg"], cfg) == conflict_type(0.0, cfg)


def test_a_creeping_vehicle_faces_the_way_it_came_not_its_velocitys_noise() -> None:
    _, batches = _scene(-1.0)
    b = batches[-1].take(np.arange(2))
    b.vel[0] = [0.3, 1.0]  # 3.8 km/h, 73 degrees off its way: what a bus at its stop can read
    b.speed[0] = float(np.hypot(*b.vel[0]))
    np.testing.assert_allclose(headings(b)[0], [-1.0, 0.0], atol=1e-3)
    b.vel[0], b.speed[0] = [-2.5, 0.0], 2.5  # moving: its velocity
    np.testing.assert_allclose(headings(b)[0], [-1.0, 0.0], atol=1e-9)


def test_no_conflict_with_a_footprint_wider_than_any_vehicle() -> None:
    cfg = DangerConfig()
    for widen, expect in ((0.0, True), (2.5, False)):
        _, batches = _scene(1.0)
        engine = EventEngine(cfg)
        raised = False
        for k, b in enumerate(batches):
            if widen:  # the standing car's box stands across two lanes (a merged blob, far away)
                b.footprint[0, :2, 1] += widen / 2
                b.footprint[0, 2:, 1] -= widen / 2
            raised |= any(a.type == "conflict" for a in engine.step(k, k / FPS, b))
        assert raised == expect, widen
