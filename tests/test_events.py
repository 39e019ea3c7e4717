"""Alert logic on scripted kinematic scenes whose right answers are known from the script."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from service.danger_config import DangerConfig
from service.events import SSAM_COLUMNS, EventEngine, HotspotMap
from service.safety import VehicleBatch, box_footprint
from service.schemas import Alert

L, W = 4.5, 1.8
DT = 0.04  # 25 fps

# A scene maps time to rows of (id, x, y, vx, vy, ax, ay): exact kinematics, as a perfect tracker sees them.
Scene = Callable[[float], list[tuple[float, ...]]]


def make_batch(
    rows: list[tuple[float, ...]], n_obs: int, predict_acc: bool = True, sigma0_m: float = 0.1
) -> VehicleBatch:
    arr = np.asarray(rows, dtype=float).reshape(-1, 7)
    ids, pos, vel, acc = arr[:, 0].astype(int), arr[:, 1:3], arr[:, 3:5], arr[:, 5:7]
    heading = np.array([math.atan2(v[1], v[0]) if np.hypot(*v) > 0.1 else 0.0 for v in vel])
    fp = np.stack([box_footprint(p, L, W, h) for p, h in zip(pos, heading, strict=True)]).reshape(-1, 4, 2)
    return VehicleBatch.from_kinematics(
        ids, pos, vel, fp, n_obs=n_obs, acc=acc if predict_acc else None, sigma0_m=sigma0_m
    )


def run(scene: Scene, duration: float, cfg: DangerConfig | None = None, **kw) -> tuple[list[Alert], EventEngine]:
    engine = EventEngine(cfg or DangerConfig(), camera="cam1")
    alerts: list[Alert] = []
    for k in range(int(round(duration / DT)) + 1):
        t = k * DT
        alerts += engine.step(k, t, make_batch(scene(t), n_obs=k + 1, **kw))
    return alerts, engine


def of(alerts: list[Alert], kind: str) -> list[Alert]:
    return [a for a in alerts if a.type == kind]


# --------------------------------------------------------------------------- scripted scenes

T_CONTACT = 20.0 / 15.0  # rear-end: 20 m bumper gap closed at 15 m/s


def rear_end(t: float) -> list[tuple[float, ...]]:
    """Follower (1) at 25 m/s hits leader (2) at 10 m/s; both then brake together at 7 m/s² to a stop."""
    if t < T_CONTACT:
        return [(1, 25 * t, 0, 25, 0, 0, 0), (2, 24.5 + 10 * t, 0, 10, 0, 0, 0)]
    tau = t - T_CONTACT
    t_stop = 17.5 / 7.0
    tau_m = min(tau, t_stop)
    x2 = 24.5 + 10 * T_CONTACT + 17.5 * tau_m - 3.5 * tau_m**2
    v = max(0.0, 17.5 - 7 * tau)
    a = -7.0 if v > 0 else 0.0
    return [(1, x2 - L + 0.3, 0, v, 0, a, 0), (2, x2, 0, v, 0, a, 0)]


def near_miss(t: float) -> list[tuple[float, ...]]:
    """Follower at 25 m/s brakes at 6 m/s² from 0.5 s down to the leader's 10 m/s; closest gap 4.25 m."""
    if t < 0.5:
        x1, v1, a1 = 25 * t, 25.0, 0.0
    elif t < 3.0:
        tau = t - 0.5
        x1, v1, a1 = 12.5 + 25 * tau - 3 * tau**2, 25 - 6 * tau, -6.0
    else:
        x1, v1, a1 = 12.5 + 25 * 2.5 - 3 * 2.5**2 + 10 * (t - 3.0), 10.0, 0.0
    return [(1, x1, 0, v1, 0, a1, 0), (2, 35 + 10 * t, 0, 10, 0, 0, 0)]


def min_gap_near_miss() -> float:
    ts = np.arange(0, 6, 0.001)
    return min(near_miss(t)[1][1] - near_miss(t)[0][1] - L for t in ts)


def steady(t: float) -> list[tuple[float, ...]]:
    """Three lanes at 90, 100, 110 km/h with 2 s headways: ordinary free flow, nothing to report."""
    rows = []
    vid = 1
    for lane, kmh in enumerate((90.0, 100.0, 110.0)):
        v = kmh / 3.6
        for k in range(4):
            rows.append((vid, (-k * 2.0 * v + v * t) % 240.0 - 40.0, 3.5 * lane, v, 0, 0, 0))
            vid += 1
    return rows


# --------------------------------------------------------------------------- crashes


def pile_up(t: float) -> list[tuple[float, ...]]:
    """The rear-end above, then a third car at 20 m/s runs into the wreck at 4.5 s and stops dead."""
    rows = rear_end(t)
    x1 = rows[0][1]
    t_hit, x_hit = 4.5, 59.7 - L + 0.3 - L  # where car 3's front meets car 1's rear once both stand
    if t < t_hit:
        rows.append((3, x_hit - 20 * (t_hit - t), 0, 20, 0, 0, 0))
    else:
        tau = min(t - t_hit, 1 / 3)
        rows.append((3, min(x_hit + 20 * tau - 30 * tau**2, x1 - 0.5), 0, max(0.0, 20 - 60 * (t - t_hit)), 0, 0, 0))
    return rows


def test_a_pile_up_at_a_crash_site_updates_that_crash_not_a_new_one():
    alerts, _ = run(pile_up, 8.0)
    crash = of(alerts, "crash_detected")
    assert len({a.id for a in crash}) == 1, [(a.id, a.t, a.vehicles) for a in crash]
    assert crash[0].vehicles == [1, 2]


def test_rear_end_contact_is_detected_once_and_updated_not_repeated():
    alerts, _ = run(rear_end, 6.0)
    crash = of(alerts, "crash_detected")
    assert crash, "the crash must be detected"
    assert len({a.id for a in crash}) == 1
    assert [a.update for a in crash] == list(range(len(crash)))
    first = crash[0]
    assert first.vehicles == [1, 2]
    # Reported once the impact signature (speed kept lost for impact_sustain_s) is in, not before contact.
    assert T_CONTACT <= first.t <= T_CONTACT + 2.5
    assert first.measures["delta_v_kmh"] == pytest.approx(15 * 3.6)
    assert first.measures["impact_decel_mps2"] >= 4.5
    assert first.severity >= 0.6
    assert first.id.startswith("cam1:crash_detected:1-2:")


def test_a_crash_is_detected_while_the_car_that_lost_its_speed_is_in_and_out_of_view():
    """A follower at 25 m/s runs into a leader at 10 m/s: both move on at 7 m/s, the follower, wrecked,
    stops within a second and the leader, pushed, goes on.  After the contact the follower, the car that
    keeps its speed lost, is out of view every other 0.3 s (the wreck hidden in another's blob, its track
    lost and found).  The leader alone, which lost little, says nothing about it: the impact signature
    waits for the follower instead of starting over (on a held-out camera that reset had a crash go
    undetected)."""

    def scene(t: float) -> list[tuple[float, ...]]:
        if t < T_CONTACT:
            return rear_end(t)
        tau = t - T_CONTACT
        x2 = 24.5 + 10 * T_CONTACT + 7 * tau
        stop = min(tau, 7 / 8)  # the follower at the leader's 7 m/s at once, then to a stop at 8 m/s2
        x1, v1 = 25 * T_CONTACT + 7 * stop - 4 * stop**2, max(0.0, 7 - 8 * tau)
        return [(1, x1, 0, v1, 0, -8.0 if v1 > 0 else 0.0, 0), (2, x2, 0, 7, 0, 0, 0)]

    def hidden(t: float) -> bool:
        return t > T_CONTACT + 0.2 and int((t - T_CONTACT) / 0.3) % 2 == 1

    engine = EventEngine(DangerConfig(), camera="cam1")
    alerts: list[Alert] = []
    for k in range(int(round(6.0 / DT)) + 1):
        t = k * DT
        rows = [r for r in scene(t) if not (r[0] == 1 and hidden(t))]
        alerts += engine.step(k, t, make_batch(rows, n_obs=k + 1))
    crash = of(alerts, "crash_detected")
    assert crash and crash[0].vehicles == [1, 2]
    assert T_CONTACT <= crash[0].t <= T_CONTACT + 3.0


def test_rear_end_crash_is_predicted_at_least_half_a_second_before_contact():
    alerts, _ = run(rear_end, 3.0)
    pred = of(alerts, "crash_predicted")
    assert pred and pred[0].vehicles == [1, 2]
    assert pred[0].t <= T_CONTACT - 0.5
    assert pred[0].measures["horizon_s"] <= DangerConfig().map_max_horizon_s
    # the predicted place is where the follower's front meets the leader: x = 25 · T_CONTACT + L / 2
    assert abs(pred[0].location_m[0] - (25 * T_CONTACT + L / 2)) < L
    assert of(alerts, "conflict")


def test_crash_predicted_with_constant_velocity_predictions_too():
    alerts, _ = run(rear_end, 3.0, predict_acc=False)
    pred = of(alerts, "crash_predicted")
    assert pred and pred[0].t <= T_CONTACT - 0.5


def test_near_miss_is_a_conflict_but_no_crash():
    assert min_gap_near_miss() == pytest.approx(4.25, abs=1e-3)
    alerts, engine = run(near_miss, 6.0)
    conflict = of(alerts, "conflict")
    assert conflict and len({a.id for a in conflict}) == 1
    assert not of(alerts, "crash_detected")
    assert not of(alerts, "crash_predicted")
    # the SSAM record holds the extremes: least TTC and largest DRAC over the frames
    ts = np.arange(0, 6.0 + 1e-9, DT)

    def exact(t):
        (_, x1, _, v1, *_), (_, x2, _, v2, *_) = near_miss(t)
        gap, closing = x2 - x1 - L, v1 - v2
        return (gap / closing, closing**2 / (2 * gap)) if closing > 0.05 else (math.inf, 0.0)

    ttc_min = min(exact(t)[0] for t in ts)
    drac_max = max(exact(t)[1] for t in ts)
    rows = list(csv.DictReader(io.StringIO(engine.ssam_csv())))
    assert len(rows) == 1
    row = rows[0]
    assert tuple(row) == SSAM_COLUMNS
    assert float(row["ttc_s"]) == pytest.approx(ttc_min, abs=1e-3)
    assert float(row["drac_mps2"]) == pytest.approx(drac_max, abs=1e-3)
    assert row["conflict_type"] == "rear_end"
    assert float(row["max_speed_kmh"]) == pytest.approx(90.0, abs=0.01)
    assert {row["vehicle_a"], row["vehicle_b"]} == {"1", "2"}


def crossing(gap_s: float) -> Scene:
    """A drives +y over a crossing at 10 m/s; B drives +x and enters it ``gap_s`` after A has left."""

    def scene(t: float) -> list[tuple[float, ...]]:
        # A's rear leaves B's path (y = 0.9) at 1.315 s; B's front enters A's path (x = -0.9) then + gap_s
        x_b = -0.9 - L / 2 + 10 * (t - 1.315 - gap_s)
        return [(1, 0, -10 + 10 * t, 0, 10, 0, 0), (2, x_b, 0, 10, 0, 0, 0)]

    return scene


def test_post_encroachment_at_a_crossing_is_a_crossing_conflict():
    alerts, engine = run(crossing(1.0), 5.0)
    [conflict] = of(alerts, "conflict")  # one incident, sent once
    assert conflict.vehicles == [1, 2]
    assert conflict.measures["ttc_s"] is None  # never on a collision course
    assert 1.0 <= conflict.measures["pet_s"] <= 1.0 + 0.5 * math.sqrt(2) / 10 + 2 * DT
    assert conflict.measures["angle_deg"] == pytest.approx(90.0)
    [row] = list(csv.DictReader(io.StringIO(engine.ssam_csv())))
    assert row["conflict_type"] == "crossing" and float(row["pet_s"]) == pytest.approx(conflict.measures["pet_s"])
    assert row["ttc_s"] == ""
    assert engine.drain_conflict_records() == []  # the incident is still open at the end of the run
    [rec] = engine.drain_conflict_records(closed_only=False)
    assert rec.vehicles == (1, 2) and engine.conflict_records() == []
    assert of(run(crossing(2.5), 6.0)[0], "conflict") == []  # PET 2.5 s: no conflict


def test_momentary_box_overlaps_between_adjacent_lanes_raise_no_crash():
    # neighbours 2.0 m apart (0.2 m clear); every second the 3D box of one jumps 0.3 m sideways
    # for a frame, as box noise does, and the footprints overlap.
    def scene(t):
        k = int(round(t / DT))
        y2 = 1.7 if k % 25 == 0 else 2.0
        return [(1, 27 * t, 0, 27, 0, 0, 0), (2, 5 + 25 * t, y2, 25, 0, 0, 0)]

    alerts, _ = run(scene, 6.0)
    assert not of(alerts, "crash_detected")
    assert not of(alerts, "conflict")


def test_steady_flow_raises_nothing():
    alerts, _ = run(steady, 20.0)
    assert alerts == []


def test_standing_queue_raises_nothing():
    # five cars standing 1 m apart with velocity noise of a tracker (±0.2 m/s)
    rng = np.random.default_rng(1)

    def scene(t):
        v = rng.normal(0, 0.2, size=(5, 2))
        return [(i + 1, i * (L + 1.0), 0, v[i, 0], v[i, 1], 0, 0) for i in range(5)]

    alerts, _ = run(scene, 10.0)
    assert alerts == []


# --------------------------------------------------------------------------- single vehicles


def test_stopped_vehicle_amid_moving_traffic_is_reported_within_5_s():
    # vehicle 1 brakes to a stop at t = 2 s in lane 0; traffic keeps passing in lane 1 at 90 km/h
    def scene(t):
        if t < 2.0:
            x1, v1, a1 = 40 + 10 * t - 2.5 * t**2, 10 - 5 * t, -5.0
        else:
            x1, v1, a1 = 50.0, 0.0, 0.0
        rows = [(1, x1, 0, v1, 0, a1, 0)]
        for k in range(6):
            rows.append((10 + k, (25 * t + 50 * k) % 300 - 100, 3.5, 25, 0, 0, 0))
        return rows

    alerts, _ = run(scene, 15.0)
    stopped = of(alerts, "stopped_vehicle")
    assert stopped and {a.vehicles[0] for a in stopped} == {1}
    assert len({a.id for a in stopped}) == 1
    t_stop = 2.0 - 2.0 / 3.6 / 5.0  # below 2 km/h from here on
    assert stopped[0].t - t_stop <= 5.0
    assert stopped[0].location_m == pytest.approx((50.0, 0.0))
    assert not of(alerts, "crash_detected")


def test_a_jam_where_nothing_moves_is_no_stopped_vehicle():
    alerts, _ = run(lambda t: [(i + 1, 8.0 * i, 3.5 * (i % 2), 0, 0, 0, 0) for i in range(6)], 15.0)
    assert alerts == []


def test_cars_queued_behind_a_stopped_car_are_not_each_reported():
    # a broken-down car (1) and two cars waiting behind it (2, 3); traffic passes in lane 1
    def scene(t):
        rows = [(1, 60.0, 0, 0, 0, 0, 0), (2, 53.0, 0, 0, 0, 0, 0), (3, 46.0, 0, 0, 0, 0, 0)]
        rows += [(10 + k, (25 * t + 50 * k) % 300 - 100, 3.5, 25, 0, 0, 0) for k in range(6)]
        return rows

    alerts, _ = run(scene, 8.0)
    assert {a.vehicles[0] for a in of(alerts, "stopped_vehicle")} == {1}


def test_a_stopped_car_whose_velocity_jitters_backwards_is_not_queued_behind_its_follower():
    # After a rear-end crash the struck car (1) stops at x = 56 m and the car that hit it (2) 7 m behind.
    # As the struck car settles, its tracker's velocity points backwards at 0.7 m/s for a few frames:
    # noise, not a car reversing, so the car behind it must not become one "ahead" of it in a queue.
    def scene(t):
        if t < 2.0:
            x1, v1, a1 = 36 + 20 * t - 5 * t**2, 20 - 10 * t, -10.0
        else:
            x1, v1, a1 = 56.0, (-0.7 if 2.2 <= t < 2.4 else 0.0), 0.0
        x2, v2 = (29 + 20 * t - 5 * t**2, 20 - 10 * t) if t < 2.0 else (49.0, 0.0)
        rows = [(1, x1, 0, v1, 0, a1, 0), (2, x2, 0, v2, 0, 0, 0)]
        rows += [(10 + k, (25 * t + 50 * k) % 300 - 100, 3.5, 25, 0, 0, 0) for k in range(6)]
        return rows

    alerts, _ = run(scene, 8.0)
    stopped = of(alerts, "stopped_vehicle")
    assert {a.vehicles[0] for a in stopped} == {1}  # the car behind waits in its queue
    assert stopped[0].t - 2.0 <= 5.0


def test_both_cars_of_a_rear_end_crash_are_reported_stopped_not_one_queued_behind_the_other():
    # the rear-end crash, the two cars then standing nose to tail in lane 0; traffic passes in lane 1
    def scene(t):
        rows = rear_end(t)
        rows += [(10 + k, (25 * t + 50 * k) % 300 - 100, 3.5, 25, 0, 0, 0) for k in range(6)]
        return rows

    alerts, _ = run(scene, 10.0)
    assert of(alerts, "crash_detected")
    stopped = of(alerts, "stopped_vehicle")
    assert {a.vehicles[0] for a in stopped} == {1, 2}
    t_rest = T_CONTACT + 17.5 / 7.0
    assert max(min(a.t for a in stopped if a.vehicles[0] == v) for v in (1, 2)) - t_rest <= 5.0


def test_speeding_against_the_camera_limit_with_tolerance():
    def scene(t):
        return [(1, 100 / 3.6 * t, 0, 100 / 3.6, 0, 0, 0), (2, 84 / 3.6 * t, 3.5, 84 / 3.6, 0, 0, 0)]

    alerts, _ = run(scene, 4.0, DangerConfig(speed_limit_kmh=80))
    sp = of(alerts, "speeding")
    assert sp and {a.vehicles[0] for a in sp} == {1}  # 84 km/h is within the 5 km/h tolerance
    assert sp[0].t >= 1.0 - 1e-9  # sustained for a second first
    assert sp[0].measures["speed_kmh"] == pytest.approx(100.0)
    assert sp[0].severity == pytest.approx(20 / 40)
    assert of(run(scene, 4.0)[0], "speeding") == []  # no limit configured: no speeding alerts


def test_close_following_sustained_and_updated():
    # follower 0.6 s behind its leader at 90 km/h for 12 s; one at 1.5 s in the next lane
    v = 25.0

    def scene(t):
        return [
            (1, v * t, 0, v, 0, 0, 0),
            (2, v * t + L + 0.6 * v, 0, v, 0, 0, 0),
            (3, v * t, 3.5, v, 0, 0, 0),
            (4, v * t + L + 1.5 * v, 3.5, v, 0, 0, 0),
        ]

    alerts, _ = run(scene, 12.0)
    cf = of(alerts, "close_following")
    assert cf and all(a.vehicles == [1, 2] for a in cf)
    assert len({a.id for a in cf}) == 1
    assert cf[0].t >= 2.0 - 1e-9
    assert cf[0].measures["headway_s"] == pytest.approx(0.6)
    assert cf[0].severity == pytest.approx(0.4)
    # the open incident is re-sent every update_period_s (5 s) with the next update number
    assert [a.update for a in cf] == list(range(len(cf))) and len(cf) >= 2
    assert cf[1].t - cf[0].t == pytest.approx(5.0, abs=DT)
    assert alerts == cf


def test_incident_closes_after_a_quiet_period_and_a_new_one_gets_a_new_id():
    cfg = DangerConfig(speed_limit_kmh=80, incident_close_s=1.0)

    def scene(t):
        fast = t < 2.0 or t > 5.0
        v = (100 if fast else 70) / 3.6
        return [(1, v * t, 0, v, 0, 0, 0)]

    sp = of(run(scene, 8.0, cfg)[0], "speeding")
    assert len({a.id for a in sp}) == 2
    assert [a.update for a in sp] == [0, 0]


# --------------------------------------------------------------------------- hot spots, export


def test_hotspots_accumulate_close_calls_and_round_trip_json():
    hm = HotspotMap(cell_m=2.0)
    for _ in range(3):
        hm.add((10.5, 1.0), "conflict", 0.5)
    hm.add((11.9, 1.9), "close_following", 0.2)  # same cell [10, 12) x [0, 2)
    hm.add((30.0, -3.0), "conflict", 0.9)
    top = hm.top(2)
    assert top[0]["x_m"] == 11.0 and top[0]["y_m"] == 1.0 and top[0]["count"] == 4
    assert top[0]["conflict"] == 3 and top[0]["close_following"] == 1
    assert top[1]["x_m"] == 31.0 and top[1]["y_m"] == -3.0
    back = HotspotMap.from_json(json.loads(json.dumps(hm.to_json())))
    assert back.top(5) == hm.top(5)
    arr = hm.to_array((0, 40, -4, 4))
    assert arr.sum() == 5 and arr[2, 5] == 4  # row of y in [0, 2) (third from -4), column of x in [10, 12)
    with pytest.raises(ValueError, match="finite"):
        hm.add((math.nan, 0))


def test_engine_adds_each_close_call_once_to_the_hotspots(tmp_path: Path):
    alerts, engine = run(near_miss, 6.0)
    n_incidents = len({a.id for a in alerts if a.type in ("conflict", "close_following", "crash_predicted")})
    assert engine.hotspots.total() == n_incidents >= 1
    path = engine.write_ssam_csv(tmp_path / "conflicts.csv")
    assert path.read_text().splitlines()[0] == ",".join(SSAM_COLUMNS)
    data = json.loads(engine.hotspots_json())
    assert sum(c["count"] for c in data["cells"]) == n_incidents


def test_alerts_serialise_to_the_alerts_jsonl_contract():
    alerts, _ = run(rear_end, 3.0)
    for a in alerts:
        line = json.loads(a.model_dump_json())
        assert {"id", "type", "frame", "t", "vehicles", "location_m", "severity", "measures"} <= set(line)
        assert all(v is None or math.isfinite(v) for v in line["measures"].values())


# --------------------------------------------------------------------------- the synthetic world


def _synth():
    try:
        from service.synth import load_truth, make_scene, render_scene
    except ImportError as err:  # the synthetic world is another part of the project
        pytest.skip(f"service.synth is not available: {err}")
    return load_truth, make_scene, render_scene


@pytest.fixture(scope="module")
def synth_truth(tmp_path_factory):
    """Ground truth (truth.json) of the rear_end, sideswipe and steady scenes, rendered small and without video."""
    load_truth, make_scene, render_scene = _synth()
    out = {}
    for name, duration in (("rear_end", 16.0), ("sideswipe", 16.0), ("steady", 24.0)):
        d = tmp_path_factory.mktemp(name)
        render_scene(make_scene(name, seed=0, duration=duration, width=320, height=180), d, False, False)
        out[name] = load_truth(d / "truth.json")
    return out


def replay_truth(truth, predict_acc: bool) -> list[Alert]:
    """Feed the scene's exact trajectories to the engine, as a perfect tracker and filter would.

    Velocity from the true speed and heading; acceleration (for constant-acceleration
    predictions) by finite difference of the true velocities.
    """
    frames: dict[int, list] = {}
    for v in truth.vehicles:
        for k, f in enumerate(v.frame):
            frames.setdefault(f, []).append((v, k))
    engine = EventEngine(DangerConfig(speed_limit_kmh=truth.speed_limit_kmh))
    prev: dict[int, tuple[float, np.ndarray]] = {}
    seen: dict[int, int] = {}
    alerts: list[Alert] = []
    for f in sorted(frames):
        rows = frames[f]
        t = rows[0][0].t[rows[0][1]]
        ids = np.array([v.id for v, _ in rows])
        pos = np.array([(v.x_m[k], v.y_m[k]) for v, k in rows])
        hd = np.radians([v.heading[k] for v, k in rows])
        sp = np.array([v.speed_kmh[k] / 3.6 for v, k in rows])
        vel = np.stack([sp * np.cos(hd), sp * np.sin(hd)], axis=1)
        fp = np.array([v.footprint_m[k] for v, k in rows])
        acc = np.zeros_like(vel)
        for n, vid in enumerate(ids.tolist()):
            if vid in prev and t > prev[vid][0]:
                acc[n] = (vel[n] - prev[vid][1]) / (t - prev[vid][0])
            prev[vid] = (t, vel[n])
            seen[vid] = seen.get(vid, 0) + 1
        n_obs = np.array([seen[v] for v in ids.tolist()])
        b = VehicleBatch.from_kinematics(ids, pos, vel, fp, n_obs=n_obs, acc=acc if predict_acc else None)
        alerts += engine.step(f, t, b)
    return alerts


@pytest.mark.parametrize("scene", ["rear_end", "sideswipe"])
@pytest.mark.parametrize("predict_acc", [True, False], ids=["const-acc", "const-vel"])
def test_synthetic_crashes_are_predicted_half_a_second_ahead_and_detected(synth_truth, scene, predict_acc):
    truth = synth_truth[scene]
    assert truth.collisions, f"the {scene} scene should script a collision"
    alerts = replay_truth(truth, predict_acc)
    for c in truth.collisions:
        pair = sorted(c.vehicles)
        pred = [a for a in of(alerts, "crash_predicted") if a.vehicles == pair]
        assert pred, f"{scene}: crash of {pair} at {c.t:.2f} s not predicted"
        assert pred[0].t <= c.t - 0.5, f"{scene}: predicted only {c.t - pred[0].t:.2f} s ahead"
        det = [a for a in of(alerts, "crash_detected") if a.vehicles == pair]
        assert det, f"{scene}: crash of {pair} at {c.t:.2f} s not detected"
        assert c.t <= det[0].t <= c.t + 2.5  # once the impact signature is sustained
        assert len({a.id for a in det}) == 1
        # the predicted place is near the true contact point (constant velocity overshoots a braking leader)
        assert math.dist(pred[0].location_m, c.location_m) < (6.0 if predict_acc else 10.0)
    crashed = {tuple(sorted(c.vehicles)) for c in truth.collisions}
    others = [a for a in alerts if a.type in ("crash_predicted", "crash_detected") and tuple(a.vehicles) not in crashed]
    assert others == []


def test_synthetic_steady_flow_raises_nothing(synth_truth):
    truth = synth_truth["steady"]
    assert not truth.collisions
    alerts = replay_truth(truth, predict_acc=True)
    # free flow: no crash, no conflict, no tailgating, nobody stopped; only true speeders (the world's
    # drivers pick their own speeds about the limit) may be reported
    assert [a for a in alerts if a.type != "speeding"] == []
    cfg = DangerConfig()
    for a in of(alerts, "speeding"):
        v = truth.vehicle(a.vehicles[0])
        k = v.index_of(a.frame)
        assert v.speed_kmh[k] > truth.speed_limit_kmh + cfg.speeding_tolerance_kmh
        # and it has been that fast for the sustain time
        recent = [s for tt, s in zip(v.t, v.speed_kmh, strict=True) if a.t - cfg.speeding_sustain_s <= tt <= a.t]
        assert min(recent) > truth.speed_limit_kmh + cfg.speeding_tolerance_kmh


def test_time_must_not_go_back():
    engine = EventEngine()
    b = make_batch([(1, 0, 0, 10, 0, 0, 0)], 5)
    engine.step(0, 1.0, b)
    with pytest.raises(ValueError, match="non-decreasing"):
        engine.step(1, 0.5, b)


def oncoming_overlap(t: float) -> list[tuple[float, ...]]:
    """Oncoming cars in their lanes (3.5 m apart) whose outlines merge in the image as they pass: the
    westbound car's track takes the merged blob (it jumps into the other lane for 0.3 s) and then keeps
    on the blob of a car parked beyond it, its speed falling to nothing, while the eastbound car drives on."""
    t_meet = 0.8  # both at x = 0
    east = (1, -20.0 + 25.0 * t, 0.0, 25.0, 0.0, 0.0, 0.0)
    if t < t_meet:
        west = (2, 20.0 - 25.0 * t, 3.5, -25.0, 0.0, 0.0, 0.0)
    elif t < t_meet + 0.3:
        west = (2, 20.0 - 25.0 * t, 0.2, -25.0, 0.0, 0.0, 0.0)  # on the merged blob
    else:
        v = max(0.0, 25.0 - 60.0 * (t - t_meet - 0.3))  # a broken track: 60 m/s² to a stop
        west = (2, 20.0 - 25.0 * (t_meet + 0.3) - 5.0 * min(t - t_meet - 0.3, 0.42), 3.5, -v, 0.0, 0.0, 0.0)
    return [east, west]


def test_vehicles_that_keep_their_speed_difference_did_not_collide():
    """After a collision the pair moves alike (or one stops); here one speed falls but the other car goes on
    at its own speed in the opposite direction: an image overlap with a broken track, not a crash."""
    alerts, _ = run(oncoming_overlap, 5.0)
    assert not of(alerts, "crash_detected")

    # oncoming cars meeting in one lane and both stopping where they touch: a crash (head-on)
    def head_on(t: float) -> list[tuple[float, ...]]:
        t_hit = (40.0 - L) / 50.0
        if t < t_hit:
            return [(1, -20.0 + 25.0 * t, 0.0, 25.0, 0.0, 0.0, 0.0), (2, 20.0 - 25.0 * t, 0.0, -25.0, 0.0, 0.0, 0.0)]
        v = max(0.0, 25.0 - 50.0 * (t - t_hit))  # crumpling to a stop, bumpers together
        return [(1, -L / 2, 0.0, v, 0.0, 0.0, 0.0), (2, L / 2, 0.0, -v, 0.0, 0.0, 0.0)]

    alerts, _ = run(head_on, 5.0)
    assert len(of(alerts, "crash_detected")) == 1


def test_a_contact_with_a_brand_new_track_is_no_crash():
    """A blob splitting in two gives a new track right against the old one, with a velocity that is still its
    prior; the same rear-end numbers between mature tracks are a crash."""
    cfg = DangerConfig()
    engine = EventEngine(cfg, camera="cam1")
    young: list[Alert] = []
    for k in range(int(round(6.0 / DT)) + 1):
        t = k * DT
        b = make_batch(rear_end(t), n_obs=k + 1)
        b.n_obs[1] = min(b.n_obs[1], cfg.contact_min_obs - 1)  # the leader's track never matures
        young += engine.step(k, t, b)
    assert not of(young, "crash_detected")
    alerts, _ = run(rear_end, 6.0)
    assert len(of(alerts, "crash_detected")) == 1


def test_a_contact_too_close_to_warn_of_is_left_to_crash_detected():
    """Vehicles first seen (as mature tracks) 0.2 s before they touch: a 'prediction' now would be box noise
    and too late to act on; the crash itself is still reported."""
    cfg = DangerConfig()
    engine = EventEngine(cfg, camera="cam1")
    alerts: list[Alert] = []
    t0 = T_CONTACT - 0.2
    for k in range(int(round(5.0 / DT)) + 1):
        t = t0 + k * DT
        alerts += engine.step(k, t, make_batch(rear_end(t), n_obs=50))
    assert not of(alerts, "crash_predicted")
    assert len(of(alerts, "crash_detected")) == 1
    assert cfg.predict_min_lead_s > 0.0


def test_braking_seconds_after_brushing_past_an_outline_is_no_crash():
    """Car 1 (25 m/s) overlaps a slow phantom (2) for a moment, as a far blob's oversized footprint can; the
    phantom's track then ends, and 1.6 s after the last touch car 1 brakes hard (9 m/s²) for a queue.  The
    speed loss is steep enough for an impact, but an impact slows a car at once: it has to begin within
    ``impact_onset_s`` of the last touch."""

    def scene(t: float) -> list[tuple[float, ...]]:
        t_brake = 2.3
        tb = max(0.0, t - t_brake)
        x1 = 25.0 * min(t, t_brake) + 25.0 * min(tb, 25.0 / 9.0) - 4.5 * min(tb, 25.0 / 9.0) ** 2
        v1 = max(0.0, 25.0 - 9.0 * tb)
        rows = [(1, x1, 0.0, v1, 0.0, -9.0 if 0 < v1 < 25.0 else 0.0, 0.0)]
        if t < 0.8:  # the phantom: touches car 1 from t = 0.33 s to 0.72 s, then its track ends
            rows.append((2, 12.0 + 2.0 * t, 0.0, 2.0, 0.0, 0.0, 0.0))
        return rows

    cfg = DangerConfig()
    alerts, _ = run(scene, 7.0, cfg)
    assert not of(alerts, "crash_detected")
    # Without the onset limit this braking would pass for the impact.
    # (the phantom drives right through car 1's outline, so the overlap check is off here too)
    alerts, _ = run(scene, 7.0, cfg.model_copy(update={"impact_onset_s": 100.0, "max_contact_overlap": 1.0}))
    assert len(of(alerts, "crash_detected")) == 1


def test_an_outline_inside_another_is_no_crash():
    """A small blob inside a standing bus's outline (2, 12 m long) creeps at 1 m/s; its track re-anchors on
    another part of the bus, its filtered speed leaps to 14 m/s, and it 'stops' again: by the numbers an
    impact.  But colliding bodies do not interpenetrate; with the overlap check off, the same is a crash."""

    def scene(t: float) -> list[tuple[float, ...]]:
        if t < 2.0:
            row = (1, 5.0 + 1.0 * t, 0.0, 1.0, 0.0, 0.0, 0.0)
        elif t < 2.2:
            row = (1, 7.0 + 14.0 * (t - 2.0), 0.0, 14.0, 0.0, 0.0, 0.0)
        else:
            row = (1, 9.8, 0.0, 0.0, 0.0, 0.0, 0.0)
        return [row, (2, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0)]

    def batch(t: float, k: int) -> VehicleBatch:
        b = make_batch(scene(t), n_obs=k + 1)
        b.footprint[1] = box_footprint(np.array([10.0, 0.0]), 12.0, 2.5, 0.0).reshape(4, 2)  # the bus
        return b

    for overlap, crashes in ((DangerConfig().max_contact_overlap, 0), (1.0, 1)):
        engine = EventEngine(DangerConfig(max_contact_overlap=overlap), camera="cam1")
        alerts: list[Alert] = []
        for k in range(int(round(5.0 / DT)) + 1):
            alerts += engine.step(k, k * DT, batch(k * DT, k))
        assert len(of(alerts, "crash_detected")) == crashes, overlap


def test_a_contact_between_vaguely_placed_vehicles_is_no_crash():
    """The rear-end crash again, but both positions known only to 2 m (far away, or coasting): footprints
    that touch at that precision touch by chance."""
    cfg = DangerConfig()
    for std, crashes in ((2.0, 0), (0.2, 1)):
        engine = EventEngine(cfg, camera="cam1")
        alerts: list[Alert] = []
        for k in range(int(round(6.0 / DT)) + 1):
            b = make_batch(rear_end(k * DT), n_obs=k + 1)
            b.pred_cov[:] = np.eye(2) * std**2
            alerts += engine.step(k, k * DT, b)
        assert len(of(alerts, "crash_detected")) == crashes, std
    assert 0.2 < cfg.contact_max_pos_std_m < 2.0


def test_no_crash_is_predicted_from_a_coasting_track():
    """The rear-end approach with the follower's track coasting (no new fix, its fix count frozen) from
    the frame it has enough fixes for a prediction: its course is an extrapolation already, no ground for
    a warning."""
    cfg = DangerConfig()
    mature = cfg.predict_min_obs - 1  # the frame at which n_obs reaches predict_min_obs
    for coast, predicted in ((True, 0), (False, 1)):
        engine = EventEngine(cfg, camera="cam1")
        alerts: list[Alert] = []
        for k in range(int(round(T_CONTACT / DT))):
            t = k * DT
            b = make_batch(rear_end(t), n_obs=k + 1)
            if coast and k >= mature:
                b.n_obs[0] = cfg.predict_min_obs
            alerts += engine.step(k, t, b)
        assert len({a.id for a in of(alerts, "crash_predicted")}) == predicted, coast  # incidents


def test_no_crash_is_predicted_from_a_footprint_wider_than_any_vehicle():
    """Two vehicles head-on in one lane, 60 m apart, closing at 55 m/s.  With the first one's footprint
    12 m x 3.9 m (on a held-out camera, a truck whose lower body was taken for shadow: its 3D box fitted
    to its upper half landed two lanes over, in the oncoming traffic), no crash is predicted: no road
    vehicle is that wide.  With a truck's 2.5 m, or a car's, the same approach is a crash warning."""

    def scene(t: float) -> list[tuple[float, ...]]:
        return [(1, 30.0 * t, 0.0, 30.0, 0.0, 0.0, 0.0), (2, 60.0 - 25.0 * t, 0.0, -25.0, 0.0, 0.0, 0.0)]

    cfg = DangerConfig()
    for width, predicted in ((3.9, 0), (2.5, 1), (W, 1)):
        engine = EventEngine(cfg, camera="cam1")
        alerts: list[Alert] = []
        for k in range(int(round(1.0 / DT))):
            b = make_batch(scene(k * DT), n_obs=k + 1)
            b.footprint[0] = box_footprint(b.pos[0], 12.0, width, 0.0).reshape(4, 2)
            alerts += engine.step(k, k * DT, b)
        assert len({a.id for a in of(alerts, "crash_predicted")}) == predicted, width
    assert 2.6 < cfg.predict_max_width_m < 3.9


def test_a_young_track_raises_no_conflict_until_its_velocity_rests_on_min_obs_fixes():
    """A track younger than `min_obs` fixes has a velocity that is still mostly its prior (on the synthetic
    suite such tracks made seven PET "crossings" on straight roads, three at 136-204 km/h): the near miss
    between a mature follower and a leader whose track stays that young raises nothing; once it matures it
    does."""
    cfg = DangerConfig()
    assert cfg.min_obs == cfg.predict_min_obs  # conflicts and crash warnings trust the same tracks

    def alerts_with_leader_fixes(cap: int) -> list[Alert]:
        engine = EventEngine(cfg, camera="cam1")
        out: list[Alert] = []
        for k in range(int(round(6.0 / DT)) + 1):
            b = make_batch(near_miss(k * DT), n_obs=k + 1)
            b.n_obs[1] = min(b.n_obs[1], cap)
            out += engine.step(k, k * DT, b)
        return out

    assert not of(alerts_with_leader_fixes(cfg.min_obs - 1), "conflict")
    assert of(alerts_with_leader_fixes(cfg.min_obs), "conflict")


def test_touching_tracks_are_a_contact_not_a_conflict():
    """Two tracks on one merged blob touch for seconds, their courses converging by box noise (TTC 0 while
    "approaching"): that is the crash detector's to judge (no impact here: no crash), not a near miss."""

    def merged(t: float) -> list[tuple[float, ...]]:
        return [(1, 25 * t, 0.0, 25, 0.0, 0, 0), (2, 25 * t + 1.0, W, 25, -0.3, 0, 0)]

    alerts, engine = run(merged, 4.0)
    assert not of(alerts, "conflict") and not of(alerts, "crash_detected")
    assert engine.ssam_csv().strip().count("\n") == 0  # (the header only)
    # The same pair 0.5 m apart and closing is a conflict (TTC under 1.5 s).
    alerts, _ = run(
        lambda t: [(1, 25 * t, 0.0, 25, 0.0, 0, 0), (2, 25 * t + 1.0, W + 0.5 - 0.4 * t, 25, -0.4, 0, 0)], 1.0
    )
    assert of(alerts, "conflict")


def test_vehicles_placed_worse_than_a_metre_raise_no_conflict():
    """Far away a pixel is metres of road: a PET over 0.5 m cells, or a TTC, between positions that uncertain
    says more of the noise than of the drivers. The crossing and the near miss raise their conflicts with
    positions known to 0.1 m, none with 1.2 m."""
    cfg = DangerConfig()
    assert cfg.contact_max_pos_std_m < 1.2
    for scene, seconds in ((crossing(1.0), 5.0), (near_miss, 6.0)):
        assert of(run(scene, seconds)[0], "conflict")
        assert not of(run(scene, seconds, sigma0_m=1.2)[0], "conflict")


def test_a_sideswipe_closes_at_the_drifting_cars_lateral_speed_though_the_centres_barely_approach():
    # Side by side, a car length apart along the road: car 1, ahead and 1.25 m/s faster, drifts across at
    # 1.8 m/s into car 2's lane; their sides meet 0.39 s later.  The centres approach at under 0.3 m/s.
    from service.safety import pair_measures

    rows = [(1, 3.6, 2.5, 24.05, -1.8, 0, 0), (2, 0.0, 0.0, 22.8, 0.0, 0, 0)]
    batch = make_batch(rows, n_obs=30)
    pm = pair_measures(batch, DangerConfig())
    assert pm.closing[0, 1] < DangerConfig().predict_min_closing_mps
    assert math.isfinite(pm.ttc[0, 1]) and 0.2 < pm.ttc[0, 1] < 0.6
    closing = EventEngine._gap_closing(pm, 0, 1)
    assert 1.0 < closing < 2.0  # the gap (about 0.6 m between the rotated footprints) over the TTC
    assert closing == pytest.approx(pm.exact_gap(0, 1) / pm.ttc[0, 1])
    # Parting vehicles keep the centres' (negative) rate: no collision course, nothing closes.
    apart = pair_measures(make_batch([(1, 3.6, 2.5, 24.05, 1.8, 0, 0), (2, 0.0, 0.0, 22.8, 0.0, 0, 0)], 30))
    assert not math.isfinite(apart.ttc[0, 1])
    assert EventEngine._gap_closing(apart, 0, 1) == pytest.approx(apart.closing[0, 1]) and apart.closing[0, 1] < 0


T_HIT = 1.0  # a follower at 90 km/h runs into a leader at 36 km/h


def _leader_after_hit(tau: float, before: float) -> tuple[float, float, float]:
    """(distance since the contact, speed, acceleration) of a leader hit at ``before`` m/s, ``tau`` s after: pushed
    on to 15 m/s over 0.5 s (as a filter sees an impact), then braking at 5 m/s² to rest; 0 when it stood."""
    if before == 0.0:
        return 0.0, 0.0, 0.0
    if tau < 0.5:
        return before * tau + 5 * tau**2, before + 10 * tau, 10.0
    u = min(tau - 0.5, 3.0)
    return 0.5 * before + 1.25 + 15 * u - 2.5 * u**2, max(0.0, 15 - 5 * (tau - 0.5)), -5.0 if tau < 3.5 else 0.0


def _hit_then_merged(t: float, leader_before: float = 10.0, standing_ahead: bool = False) -> list[tuple[float, ...]]:
    """The follower (1) reaches the leader (2) at ``T_HIT``; from 0.12 s after, the two are one blob and only the
    leader's track is left.  ``standing_ahead``: a third vehicle stands 2 m beyond where the leader comes to rest."""
    x_hit = 30.0 + leader_before * T_HIT
    if t < T_HIT:
        x2, v2, a2 = 30.0 + leader_before * t, leader_before, 0.0
    else:
        d, v2, a2 = _leader_after_hit(t - T_HIT, leader_before)
        x2 = x_hit + d
    rows: list[tuple[float, ...]] = [(2, x2, 0, v2, 0, a2, 0)]
    if t < T_HIT + 0.12:
        rows.append((1, x_hit - L + 25 * (t - T_HIT), 0, 25, 0, 0, 0))
    if standing_ahead:
        rows.append((3, x_hit + _leader_after_hit(10.0, leader_before)[0] + L + 2.0, 0, 0, 0, 0, 0))
    return rows


def test_a_car_struck_from_behind_that_comes_to_rest_alone_in_its_blob_is_a_crash():
    # Pushed on by the impact, the leader is below its 36 km/h again only 1.5 s later and loses 20 km/h of
    # it at 2 m/s² on average: the fast-drop signature's onset window has passed by then.  Coming to rest
    # after a contact this hard, the other vehicle gone into its blob, is the impact's signature.
    alerts, _ = run(_hit_then_merged, 6.0)
    det = of(alerts, "crash_detected")
    assert det and det[0].vehicles == [1, 2]
    assert T_HIT + 3.4 < det[0].t <= T_HIT + 4.4  # at rest (under 5 km/h) from 3.4 s, for impact_sustain_s
    assert math.dist(det[0].location_m, (30.0 + 10.0 * T_HIT - L / 2, 0.0)) < L  # where they hit


def test_no_crash_when_the_one_left_was_standing_or_stops_in_a_queue():
    # A standing car whose blob a passing one merged with lost no speed: nothing to read as an impact ...
    standing, _ = run(lambda t: _hit_then_merged(t, leader_before=0.0), 6.0)
    assert of(standing, "crash_detected") == []
    # ... and one that comes to rest behind another standing vehicle waits in a queue.
    queued, _ = run(lambda t: _hit_then_merged(t, standing_ahead=True), 6.0)
    assert of(queued, "crash_detected") == []


def test_wrecks_whose_outlines_merged_into_one_are_a_crash_when_they_were_seen_closing_before():
    # The merged blob gives both tracks the leader's footprint for the frames before one is dropped: one
    # outline inside the other, which alone reads as a bigger vehicle's blob.  These two were apart and
    # closing (a conflict, a crash warning) just before, so the one left coming to rest is the crash.
    def merged(t: float) -> list[tuple[float, ...]]:
        rows = _hit_then_merged(t)
        if T_HIT <= t < T_HIT + 0.12:
            rows[1] = (1, rows[0][1], 0, 25, 0, 0, 0)  # (the follower on the leader's footprint)
        return rows

    alerts, engine = run(merged, 6.0)
    assert of(alerts, "conflict") and of(alerts, "crash_predicted")
    det = of(alerts, "crash_detected")
    assert det and det[0].vehicles == [1, 2] and T_HIT + 3.4 < det[0].t <= T_HIT + 4.4


def test_two_tracks_on_one_outline_from_the_start_are_no_crash_when_one_of_them_stops():
    # Two tracks on one vehicle's blob (a truck's outline and a part of it), the second with a wrong velocity,
    # never apart: when the part's track is dropped and the vehicle comes to rest, nothing crashed.
    def one_blob(t: float) -> list[tuple[float, ...]]:
        d, v, a = _leader_after_hit(max(t - T_HIT, 0.0), 10.0) if t >= T_HIT else (10.0 * t - 10.0 * T_HIT, 10.0, 0.0)
        rows: list[tuple[float, ...]] = [(2, 40.0 + d, 0, v, 0, a, 0)]
        if t < T_HIT + 0.12:
            rows.append((1, 40.0 + d, 0, 25, 0, 0, 0))
        return rows

    alerts, _ = run(one_blob, 6.0)
    assert of(alerts, "crash_detected") == []


def _hit_between_frames(t: float, last_gap_m: float) -> list[tuple[float, ...]]:
    """`_hit_then_merged`'s cars, but they meet between two frames: the last frame that shows the follower
    (``T_HIT - DT``) has it ``last_gap_m`` behind the leader, closing at 15 m/s, and in the next one it is
    already inside the leader's blob (only the leader's track is left)."""
    rows = _hit_then_merged(t)
    if t > T_HIT - DT / 2:
        return rows[:1]
    x2 = rows[0][1]
    gap = last_gap_m + 15.0 * (T_HIT - DT - t)
    return [rows[0], (1, x2 - L - gap, 0, 25, 0, 0, 0)]


def test_a_rear_end_that_meets_between_two_frames_is_still_a_contact():
    # At 15 m/s closing each frame shows the follower 0.6 m nearer: the last one before it vanishes into the
    # leader's blob shows it up to that far behind, here 0.25 m (they meet 17 ms later), never within
    # `contact_gap_m` (5 cm).  The impact's signature follows: it is a crash.
    alerts, _ = run(lambda t: _hit_between_frames(t, 0.25), 6.0)
    det = of(alerts, "crash_detected")
    assert det and det[0].vehicles == [1, 2]

    # Neighbours 0.2 m apart that close far slower than that in a frame do not touch.
    def side(t: float) -> list[tuple[float, ...]]:
        return [
            (1, 10 * t, 0, 10, 0, 0, 0),
            (2, 10 * t, W + 0.2 + max(0.0, 0.1 - 0.5 * t), 10, -0.5 if t < 0.2 else 0, 0, 0),
        ]

    alerts, engine = run(side, 3.0)
    assert of(alerts, "crash_detected") == [] and not engine._contacts
