"""BrnoCompSpeed: loading, the evaluation (eval-brno), distances, crashcast's kinematics over tracks.

Synthetic recordings are built from an exact calibration, so every expected figure is known;
the real files (``../shared/data/brnocompspeed``) check the published figures.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from typer.testing import CliRunner

from crashcast.cli import app
from service.brno import (
    BrnoFormatError,
    ResultCar,
    SystemResult,
    brno_plane_points,
    evaluate,
    ground_truth_from_dict,
    load_ground_truth,
    load_system_result,
    system_result_from_dict,
    system_result_to_dict,
)
from service.brno.distances import DistanceTable, calibration_from_segments, leave_one_out, measure_with_calibration
from service.brno.evaluate import _crossings, _Ragged, lane_of_points
from service.calibration import Calibration, CalibrationError
from service.geometry import image_to_road, road_distance, road_to_image

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "brnocompspeed"
FPS = 25.0
# A camera like session0_center's (OptCalib): x along the traffic, away from the camera.
CAL = Calibration(np.array([144.737, 34.7794]), np.array([12183.58, 615.45]), np.array([960.5, 540.5]), 0.0182259)
LANE_Y = np.array([4.0, 7.5, 11.0, 14.5])  # road y of the lane-dividing lines: lanes 0, 1, 2
LINE_X = np.array([55.0, 45.0, 35.0])  # road x of measurement lines 0, 1, 2 (line 0 is crossed last)


def _image_line(cal: Calibration, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    p = road_to_image(cal, np.array([a, b]))
    return np.cross(np.append(p[0], 1.0), np.append(p[1], 1.0))


def _gt_dict(cars: list[dict], cal: Calibration = CAL, invalid: set[int] | None = None) -> dict:
    """A gt_data dict as the pickle holds it: lines, lanes, segments, cars."""
    seg = [((40.0, 5.0), (47.0, 5.0), True), ((47.0, 5.0), (54.0, 5.0), True), ((40.0, 12.5), (47.0, 12.5), True)]
    seg += [((40.0, 5.0), (40.0, 12.5), False), ((54.0, 5.0), (54.0, 8.5), False), ((47.0, 8.0), (47.0, 12.0), False)]
    dm = []
    for a, b, along in seg:
        p = road_to_image(cal, np.array([a, b]))
        dm.append(
            {
                "p1": np.append(p[0], 1.0),
                "p2": np.append(p[1], 1.0),
                "distance": float(np.hypot(b[0] - a[0], b[1] - a[1])),
                "toVP1": along,
            }
        )
    return {
        "fps": FPS,
        "measurementLines": [_image_line(cal, (x, 0.0), (x, 20.0)) for x in LINE_X],
        "laneDivLines": [_image_line(cal, (20.0, y), (90.0, y)) for y in LANE_Y],
        "invalidLanes": invalid or set(),
        "distanceMeasurement": dm,
        "cars": cars,
    }


def _gt_car(car_id: int, speed_ms: float, x0: float, t0: float, lane: int, valid: bool = True) -> dict:
    """GT crossing times of a car at x0 (road) at time t0 s, constant speed along x."""
    times = t0 + (LINE_X - x0) / speed_ms
    inter = [{"measurementLineId": i, "videoTime": float(times[i])} for i in (2, 1, 0)]
    return {"carId": car_id, "speed": speed_ms * 3.6, "valid": valid, "laneIndex": {lane}, "intersections": inter}


def _track(
    car_id: int, speed_ms: float, x0: float, t0: float, lane: int, n: int = 75, cal: Calibration = CAL
) -> ResultCar:
    """The image track (road-contact point per frame) of the same car, starting at frame t0*FPS."""
    f0 = round(t0 * FPS)
    frames = np.arange(f0, f0 + n, dtype=np.float64)
    x = x0 + speed_ms * (frames / FPS - t0)
    y = np.full(n, 0.5 * (LANE_Y[lane] + LANE_Y[lane + 1]))
    return ResultCar(car_id, frames, road_to_image(cal, np.column_stack([x, y])))


def road_x(car: ResultCar) -> np.ndarray:
    return image_to_road(CAL, car.pos)[:, 0]


def _result(cars: list[ResultCar], cal: Calibration = CAL) -> SystemResult:
    return SystemResult(cal, tuple(cars))


# --------------------------------------------------------------------------- synthetic: exact answers


def test_perfect_tracks_give_zero_error_and_full_recall() -> None:
    speeds = [20.0, 25.0, 30.0]
    gt = ground_truth_from_dict(
        _gt_dict([_gt_car(i, v, 25.0, 2.0 + 4 * i, lane=i) for i, v in enumerate(speeds)]), "synthetic"
    )
    res = _result([_track(100 + i, v, 25.0, 2.0 + 4 * i, lane=i) for i, v in enumerate(speeds)])
    med = evaluate(gt, res, "median")
    assert med.recall == 1.0 and med.false_positives == 0 and med.speed_abs.n == 3
    assert med.speed_abs.worst < 1e-6  # every 5-point speed is exact
    assert sorted(m.car_id for m in med.matches) == [100, 101, 102]
    assert [m.lane for m in med.measured] == [0, 1, 2]
    full = evaluate(gt, res, "full")
    # The crossing time comes from a straight-line fit of frame vs image distance over 6
    # points of a perspective track: close (under a tenth of a frame) but not exact.
    assert full.speed_rel.worst < 0.3 and full.recall == 1.0
    for m in full.measured:  # end-crossing times match the truth to a fraction of a frame
        gt_car = next(c for c in gt.cars if c.car_id == m.car_id - 100)
        assert abs(m.time_last - gt_car.time_last) < 0.1 / FPS


def test_speed_error_follows_the_scale_error_exactly() -> None:
    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 22.0, 25.0, 1.0, lane=1)]))
    track = _track(7, 22.0, 25.0, 1.0, lane=1)
    ev = evaluate(gt, _result([track], CAL.with_scale(CAL.scale * 1.1)), "median")
    assert ev.speed_rel.mean == pytest.approx(10.0, abs=1e-6)
    assert ev.speed_abs.mean == pytest.approx(0.1 * 22.0 * 3.6, abs=1e-5)
    # The distance measures see the same 10 %, and name the scale that would be right.
    assert ev.distance_rel.mean == pytest.approx(10.0, abs=1e-6)
    assert ev.distance_vp1_rel.worst == pytest.approx(10.0, abs=1e-6)
    assert ev.pure_calib_rel.worst < 1e-6  # ratios do not depend on the scale
    assert ev.correct_scale_vp1 == pytest.approx(CAL.scale, rel=1e-9)


@pytest.mark.parametrize(("shift_s", "matched"), [(0.1, True), (0.19, True), (0.25, False), (-0.25, False)])
def test_matching_window_is_0_2_seconds(shift_s: float, matched: bool) -> None:
    # Cars before and after in another lane open the GT time window [first, last).
    gt = ground_truth_from_dict(
        _gt_dict([_gt_car(i, 25.0, 25.0, t0, lane=ln) for i, (t0, ln) in enumerate([(2.0, 0), (0.5, 1), (8.0, 1)])])
    )
    car = _track(5, 25.0, 25.0, 2.0, lane=0)
    shifted = replace(car, frames=car.frames + shift_s * FPS)  # same path, seen later/earlier
    others = [_track(6, 25.0, 25.0, 0.5, lane=1), _track(7, 25.0, 25.0, 8.0, lane=1)]
    ev = evaluate(gt, _result([shifted, *others]))
    assert ev.recall == pytest.approx(1.0 if matched else 2 / 3)
    # An unmatched car whose end crossing lies inside the GT time window is a false positive.
    assert ev.false_positives == (0 if matched else 1)
    assert ev.matches[0].matched is matched


def test_a_car_in_another_lane_does_not_match() -> None:
    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=1)]))
    ev = evaluate(gt, _result([_track(5, 25.0, 25.0, 2.0, lane=0)]))
    assert ev.recall == 0.0 and ev.measured[0].lane == 0


def test_invalid_gt_cars_are_not_scored_and_one_car_may_match_two() -> None:
    # Two GT cars 0.1 s apart in one lane, one of them invalid, and a single system car:
    # the original evaluator lets one system car match both (no one-to-one constraint).
    gt = ground_truth_from_dict(
        _gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0), _gt_car(1, 25.0, 25.0, 2.1, lane=0, valid=False)])
    )
    ev = evaluate(gt, _result([_track(9, 25.0, 25.0, 2.0, lane=0)]))
    assert ev.n_gt == 2 and ev.n_gt_valid == 1 and ev.recall == 1.0
    assert [m.matched for m in ev.matches] == [True, True] and ev.speed_abs.n == 1


def test_filters_drop_what_the_original_drops() -> None:
    gt_cars = [_gt_car(0, 25.0, 25.0, 2.0, lane=0), _gt_car(1, 25.0, 25.0, 8.0, lane=1)]
    gt = ground_truth_from_dict(_gt_dict(gt_cars, invalid={2}))
    good = _track(1, 25.0, 25.0, 2.0, lane=0)
    short = replace(good, car_id=2, frames=good.frames[:5], pos=good.pos[:5])  # 5 points: too few
    late = replace(_track(3, 25.0, 25.0, 2.0, lane=1), frames=good.frames + 1000 * FPS)  # after the last GT
    invalid_lane = _track(4, 25.0, 25.0, 5.0, lane=2)
    outside = ResultCar(5, good.frames, good.pos + [0.0, 300.0])  # below the lane lines
    never_between = replace(good, car_id=6, frames=good.frames[:8], pos=good.pos[:8])  # stops before line 2
    at_border = ResultCar(8, good.frames, np.column_stack([np.full(75, 5.0), good.pos[:, 1]]))  # x < 10 px
    res = _result([good, short, late, invalid_lane, outside, never_between, at_border])
    ev = evaluate(gt, res)
    assert ev.filtered_out == {
        "scalar_positions": 0,
        "first_seen_after_last_gt": 1,
        "too_few_points": 2,  # the short track, and the one whose points all lie at the border
        "outside_lanes": 1,
        "in_invalid_lane": 1,
        "not_between_lines": 1,
    }
    assert ev.n_scored == 1 and ev.recall == 0.5 and ev.false_positives == 0


def test_reported_mode_scores_the_files_own_speed() -> None:
    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0), _gt_car(1, 20.0, 25.0, 6.0, lane=1)]))
    a = replace(_track(1, 25.0, 25.0, 2.0, lane=0), speed_kmh=np.array([25.0 * 3.6 + 2.0]))  # per car
    b = _track(2, 20.0, 25.0, 6.0, lane=1)
    per_frame = np.full(len(b.frames), 500.0)  # wrong everywhere but at the last point between the lines
    last_inside = int(np.nonzero(road_x(b) <= LINE_X[0])[0][-1])
    per_frame[last_inside] = 20.0 * 3.6 - 1.0
    b = replace(b, speed_kmh=per_frame)
    ev = evaluate(gt, _result([a, b]), "reported")
    errs = sorted(m.speed - m.gt_speed for m in ev.matches)
    assert errs == pytest.approx([-1.0, 2.0], abs=1e-9)
    with pytest.raises(ValueError, match="speed_kmh"):
        evaluate(gt, _result([_track(1, 25.0, 25.0, 2.0, lane=0)]), "reported")


def test_crossing_fit_matches_a_per_track_reference() -> None:
    """The vectorised crossing fit equals the definition applied track by track."""
    rng = np.random.default_rng(3)
    n_per = rng.integers(6, 30, size=12)
    owner = np.repeat(np.arange(12), n_per)
    x = rng.uniform(300, 1500, owner.size)
    y = rng.uniform(300, 1000, owner.size)
    f = np.concatenate([np.sort(rng.choice(500, k, replace=False)).astype(float) for k in n_per])
    line = np.array([0.01, 1.0, -650.0])
    tr = _Ragged(x, y, f, owner, 12, np.zeros(owner.size, dtype=np.int64))
    xy, t = _crossings(tr, line, 6)
    for c in range(12):
        m = owner == c
        d = np.abs(x[m] * line[0] + y[m] * line[1] + line[2]) / np.hypot(*line[:2])
        near = np.argsort(d, kind="stable")[:6]
        s, b = scipy.stats.linregress(x[m][near], y[m][near])[:2]
        hit = np.cross([s, -1.0, b], line)
        hit = hit[:2] / hit[2]
        ref = np.array([-b / s, 0.0])
        feet = np.array([[px, py] for px, py in zip(x[m][near], y[m][near], strict=True)])
        r = (s * feet[:, 0] - feet[:, 1] + b) / (s * s + 1)
        feet = feet - r[:, None] * np.array([s, -1.0])
        ts, tb = scipy.stats.linregress(np.linalg.norm(feet - ref, axis=1), f[m][near])[:2]
        assert xy[c] == pytest.approx(hit, rel=1e-9)
        assert t[c] == pytest.approx(ts * np.linalg.norm(hit - ref) + tb, rel=1e-9, abs=1e-6)
    # A vertical track (all x equal) has no fitted line: NaN, which the evaluator counts as a failure.
    flat = _Ragged(np.full(8, 700.0), np.linspace(300, 900, 8), np.arange(8.0), np.zeros(8, int), 1, np.arange(8))
    assert np.all(np.isnan(_crossings(flat, line, 6)[0]))


def test_lanes_of_points_follow_the_lane_lines() -> None:
    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0)]))
    ys = np.array([5.0, 9.0, 13.0, 2.0, 16.0])
    pts = road_to_image(CAL, np.column_stack([np.full(5, 45.0), ys]))
    assert lane_of_points(pts, gt.lane_div_lines).tolist() == [0, 1, 2, -1, -1]


def test_brno_projection_measures_what_service_geometry_measures() -> None:
    rng = np.random.default_rng(0)
    pairs = road_to_image(CAL, rng.uniform([25, 2], [80, 16], size=(40, 2))).reshape(20, 4)
    a, b = brno_plane_points(CAL, pairs[:, :2]), brno_plane_points(CAL, pairs[:, 2:])
    ours = road_distance(CAL, pairs)
    assert np.allclose(CAL.scale * np.linalg.norm(a - b, axis=1), ours, rtol=1e-12)


# --------------------------------------------------------------------------- distances


def test_distances_from_the_exact_calibration_and_leave_one_out_are_exact() -> None:
    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0)]))
    table = DistanceTable.of(measure_with_calibration(gt, CAL))
    assert table.along.n == 3 and table.across.n == 3
    assert table.along.mean_rel_pct < 1e-9 and table.across.mean_rel_pct < 1e-9
    cal, errs, ref_along = leave_one_out(gt, CAL.pp)
    assert len(errs.measured_m) == 6 * 5 and ref_along.sum() == 3 * 5
    assert np.max(errs.rel_pct) < 1e-6
    assert cal.focal == pytest.approx(CAL.focal, rel=1e-6)


def test_self_calibration_needs_two_segments_per_group() -> None:
    raw = _gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0)])
    raw["distanceMeasurement"] = [d for d in raw["distanceMeasurement"] if not d["toVP1"]] + [
        next(d for d in raw["distanceMeasurement"] if d["toVP1"])
    ]
    with pytest.raises(CalibrationError, match="1 segment.*along the road.*at least 2"):
        calibration_from_segments(ground_truth_from_dict(raw), CAL.pp)


# --------------------------------------------------------------------------- crashcast's kinematics


def test_kinematics_over_a_perfect_track_recovers_its_speed() -> None:
    from service.brno.tracks import rerun_kinematics
    from service.kinematics import KinematicsConfig

    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0), _gt_car(1, 30.0, 25.0, 2.0, lane=2)]))
    res = _result([_track(1, 25.0, 25.0, 2.0, lane=0), _track(2, 30.0, 25.0, 2.0, lane=2)])
    new, stats = rerun_kinematics(res, FPS, KinematicsConfig(model="cv"))
    assert stats.n_points == 150 and stats.n_dropped_above_horizon == 0
    assert np.isnan(new.cars[0].speed_kmh[0])  # no speed from a single observation
    reread = system_result_from_dict(system_result_to_dict(new))  # through the file format
    ev = evaluate(gt, reread, "reported")
    assert ev.recall == 1.0 and ev.speed_abs.worst < 0.1
    assert evaluate(gt, reread, "median").speed_abs.worst < 0.1


# --------------------------------------------------------------------------- files and bad input


def test_ground_truth_pickle_round_trip_and_hostile_pickles(tmp_path: Path) -> None:
    raw = _gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0)])
    p = tmp_path / "gt_data.pkl"
    p.write_bytes(pickle.dumps(raw, protocol=2))
    gt = load_ground_truth(p)
    assert gt.fps == FPS and gt.cars[0].lanes == frozenset({0}) and gt.distance_pairs.shape == (6, 4)

    class Evil:
        def __reduce__(self) -> tuple:
            return (print, ("pwned",))

    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"fps": Evil()}, protocol=2))
    with pytest.raises(BrnoFormatError, match=r"refers to (__builtin__|builtins)\.print"):
        load_ground_truth(evil)
    with pytest.raises(BrnoFormatError, match="no such file"):
        load_ground_truth(tmp_path / "missing.pkl")
    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2], protocol=2))
    with pytest.raises(BrnoFormatError, match="expected a dict"):
        load_ground_truth(tmp_path / "list.pkl")
    del raw["laneDivLines"]
    with pytest.raises(BrnoFormatError, match="missing key.*laneDivLines"):
        ground_truth_from_dict(raw)


def test_result_json_shape_errors(tmp_path: Path) -> None:
    good = system_result_to_dict(_result([_track(1, 25.0, 25.0, 2.0, lane=0)]))
    back = system_result_from_dict(good)
    assert np.allclose(back.cars[0].pos, _track(1, 25.0, 25.0, 2.0, lane=0).pos)

    def bad(mutate, match: str) -> None:  # noqa: ANN001
        d = json.loads(json.dumps(good))
        mutate(d)
        with pytest.raises(BrnoFormatError, match=match):
            system_result_from_dict(d, "r.json")

    bad(lambda d: d.pop("camera_calibration"), "camera_calibration: Field required")
    bad(lambda d: d.update(cars={"id": 1}), "cars: Input should be a valid list")
    bad(lambda d: d["cars"][0]["posX"].pop(), r"lengths 75, 74, 75; expected three lists of the same length")
    bad(lambda d: d["cars"][0].update(frames=[]), "frames is empty")
    bad(lambda d: d["camera_calibration"].update(scale=-1), "scale")
    bad(lambda d: d["camera_calibration"].update(vp2=[900.0, 300.0]), "not a valid camera")
    bad(lambda d: d["cars"][0].update(speed_kmh=[1.0, 2.0]), "speed_kmh has 2 values")
    # posX as a single number: dropped as the original drops it, and counted.
    d = json.loads(json.dumps(good))
    d["cars"][0].update(posX=3.0, posY=4.0)
    assert system_result_from_dict(d).scalar_position_ids == (1,)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(BrnoFormatError, match="not valid JSON"):
        load_system_result(tmp_path / "broken.json")
    with pytest.raises(BrnoFormatError, match="no such file"):
        load_system_result(tmp_path / "nope.json")
    gt = ground_truth_from_dict(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0)]))
    with pytest.raises(ValueError, match="mode must be one of"):
        evaluate(gt, back, "mean")


def test_cli_eval_brno_on_synthetic_files(tmp_path: Path) -> None:
    gt_path = tmp_path / "gt_data.pkl"
    gt_path.write_bytes(pickle.dumps(_gt_dict([_gt_car(0, 25.0, 25.0, 2.0, lane=0)]), protocol=2))
    res_path = tmp_path / "system.json"
    res_path.write_text(json.dumps(system_result_to_dict(_result([_track(1, 25.0, 25.0, 2.0, lane=0)]))))
    runner = CliRunner()
    out = runner.invoke(app, ["eval-brno", str(gt_path), str(res_path), "--json"])
    assert out.exit_code == 0, out.output
    payload = json.loads(out.output)
    assert payload["recall"] == 1.0 and payload["speed_abs"]["mean"] < 1e-6 and payload["mode"] == "median"
    table = runner.invoke(app, ["eval-brno", str(gt_path), str(res_path), "--mode", "full"])
    assert table.exit_code == 0 and "recall: 1.000" in table.output and "speed, absolute" in table.output
    missing = runner.invoke(app, ["eval-brno", str(tmp_path / "x.pkl"), str(res_path)])
    assert missing.exit_code == 2 and "no such file" in missing.output
    wrong = runner.invoke(app, ["eval-brno", str(gt_path), str(res_path), "--mode", "avg"])
    assert wrong.exit_code == 2 and "--mode must be one of" in wrong.output


# --------------------------------------------------------------------------- the real files


def _need_data() -> None:
    if not (DATA / "session0_center" / "gt_data.pkl").exists():
        pytest.skip(f"BrnoCompSpeed ground truth not found at {DATA}")


@pytest.mark.parametrize(
    ("fname", "mean", "median"),
    [("system_dubska_bmvc14.json", 11.97, 11.79), ("system_dubska_optimal_calib.json", 0.60, 0.54)],
)
def test_published_results_reproduce_the_quoted_figures(fname: str, mean: float, median: float) -> None:
    _need_data()
    gt = load_ground_truth(DATA / "session0_center" / "gt_data.pkl")
    res = load_system_result(DATA / "results" / "session0_center" / fname)
    ev = evaluate(gt, res, "median")
    assert round(ev.speed_abs.mean, 2) == mean and round(ev.speed_abs.median, 2) == median
    assert ev.recall == pytest.approx(32 / 34) and round(ev.recall, 3) == 0.941
    assert ev.n_gt_valid == 34 and ev.n_crossing_errors == 0


def test_real_ground_truth_loads_as_described() -> None:
    _need_data()
    s0 = load_ground_truth(DATA / "session0_center" / "gt_data.pkl")
    assert (s0.fps, len(s0.cars), len(s0.measurement_lines), len(s0.lane_div_lines)) == (25.0, 34, 3, 4)
    assert (len(s0.distances), int(s0.to_vp1.sum())) == (10, 4)
    assert [int(c.crossing_lines[-1]) for c in s0.cars] == [0] * 34  # the last-listed crossing is line 0
    s6 = load_ground_truth(DATA / "session6_center" / "gt_data.pkl")
    assert s6.invalid_lanes == frozenset({2}) and s6.fps == 50.0 and s6.cars[0].acceleration is not None


def test_published_calibrations_measure_the_segments_as_brno_does() -> None:
    _need_data()
    refs = json.loads((DATA / "reference_calibrations_extracted.json").read_text())
    opt = []
    for rec, systems in refs.items():
        gt = load_ground_truth(DATA / rec / "gt_data.pkl")
        for system, entry in systems.items():
            cc = entry["camera_calibration"]
            cal = Calibration(np.array(cc["vp1"]), np.array(cc["vp2"]), np.array(cc["pp"]), cc["scale"])
            errs = measure_with_calibration(gt, cal)
            pairs = gt.distance_pairs
            brno = cal.scale * np.linalg.norm(
                brno_plane_points(cal, pairs[:, :2]) - brno_plane_points(cal, pairs[:, 2:]), axis=1
            )
            assert np.allclose(errs.measured_m, brno, rtol=1e-12)
            if system == "dubska_optimal_calib":
                opt.append(errs)
    along = np.concatenate([e.rel_pct[e.to_vp1] for e in opt])
    # OptCalib's scale fits the ground truth: small errors along the road on every recording.
    assert len(opt) == 15 and np.mean(along) < 2.0 and np.median(along) < 1.5
