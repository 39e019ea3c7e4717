"""`crashcast analyze` and `crashcast eval` end to end on a rendered scene with exact truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.analyze import SETTLED_FIXES, CarTrack
from service.schemas import Alert, FrameState
from service.synth.render import render_scene
from service.synth.scenes import make_scene
from service.synth.truth import SceneTruth, VehicleTruth, load_truth


def _cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "crashcast", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def rear_end(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 960x540 rear-end scene, analysed once with the noisy-lines calibration."""
    root = tmp_path_factory.mktemp("rear_end")
    scene = root / "scene"
    render_scene(make_scene("rear_end", seed=3, duration=16.0, width=960, height=540), scene, progress=False)
    out = root / "analyze"
    res = _cli("analyze", str(scene / "video.mp4"), "-c", str(scene / "lines.json"), "-o", str(out), "-q")
    assert res.returncode == 0, res.stderr
    return scene, out


def test_outputs_follow_the_formats(rear_end: tuple[Path, Path]) -> None:
    scene, out = rear_end
    system = json.loads((out / "system.json").read_text())
    assert set(system["camera_calibration"]) == {"vp1", "vp2", "pp", "scale"}
    assert system["cars"], "no vehicle tracked"
    for car in system["cars"]:
        assert len(car["frames"]) == len(car["posX"]) == len(car["posY"]) >= 2
        assert car["frames"] == sorted(car["frames"])
        assert min(car["posX"]) >= 0 and max(car["posX"]) < 960 and min(car["posY"]) >= 0 and max(car["posY"]) < 540
        # (A track with fewer fixes than SETTLED_FIXES has no speed: its velocity is the filter's first guesses.)
        assert isinstance(car["speed_kmh"], float) or (car["speed_kmh"] is None and len(car["frames"]) < SETTLED_FIXES)
    states = [FrameState.model_validate_json(line) for line in (out / "states.jsonl").read_text().splitlines()]
    assert [s.frame for s in states] == list(range(len(states))) and len(states) == 16 * 25
    moving = [v for s in states for v in s.vehicles]
    assert moving and all(set(v.pred) == {"0.12", "0.24"} for v in moving)
    for line in (out / "alerts.jsonl").read_text().splitlines():
        Alert.model_validate_json(line)
    timing = json.loads((out / "timing.json").read_text())
    assert timing["frames"] == len(states) and timing["wall_s"] > 0
    assert {"decode", "detect", "track", "box3d", "kinematics", "motion", "danger"} <= set(timing["ms_per_frame"])


def test_states_mark_the_first_guesses_of_young_tracks(rear_end: tuple[Path, Path]) -> None:
    """``speed_settled`` is False while a track has had fewer than six fixes on its course: those speeds are
    the filter's first guesses, far worse than the rest (a dashboard shows them as such), and system.json's
    speed of a car is the median of exactly its settled measured frames (not always a suffix of them: a track
    whose position jumped back onto its vehicle starts a new course)."""
    scene, out = rear_end
    truth = load_truth(scene)
    at = {(v.id, f): k for v in truth.vehicles for k, f in enumerate(v.frame)}
    by_frame: dict[int, list] = {}
    for v in truth.vehicles:
        for f in v.frame:
            by_frame.setdefault(f, []).append(v)
    err = {True: [], False: []}
    state_of: dict[tuple[int, int], dict] = {}
    for line in (out / "states.jsonl").read_text().splitlines():
        st = json.loads(line)
        for e in st["vehicles"]:
            assert isinstance(e["speed_settled"], bool)
            state_of[(e["id"], st["frame"])] = e
            near = [(np.hypot(e["x_m"] - v.x_m[at[v.id, st["frame"]]], e["y_m"] - v.y_m[at[v.id, st["frame"]]]), v)
                    for v in by_frame.get(st["frame"], [])]  # fmt: skip
            if near and min(near, key=lambda d: d[0])[0] < 2.5:
                v = min(near, key=lambda d: d[0])[1]
                err[e["speed_settled"]].append(abs(e["speed_kmh"] - v.speed_kmh[at[v.id, st["frame"]]]))
    assert len(err[False]) >= 10 and len(err[True]) >= 500, {k: len(x) for k, x in err.items()}
    assert np.median(err[False]) > 2 * np.median(err[True]), (np.median(err[False]), np.median(err[True]))
    left_out = []
    for car in json.loads((out / "system.json").read_text())["cars"]:
        settled = [
            state_of[(car["id"], f)]["speed_kmh"] for f in car["frames"] if state_of[(car["id"], f)]["speed_settled"]
        ]
        assert car["speed_kmh"] == (pytest.approx(float(np.median(settled)), abs=1e-9) if settled else None), car["id"]
        left_out.append(len(car["frames"]) - len(settled))
    assert max(left_out) >= SETTLED_FIXES - 1  # the young tracks' first guesses are left out


def test_a_young_tracks_first_speeds_are_left_out() -> None:
    car = CarTrack(cls="car")
    guesses = [113.0, 365.0, 425.0, 97.0, 240.0]  # a far track's first velocities: the filter's guesses
    for f, v in enumerate(guesses, start=1):
        car.add(f, np.array([10.0, 20.0]), v, fixes=f)
    assert car.speed_kmh is None and car.frames == [1, 2, 3, 4, 5]
    for f in range(6, 10):
        car.add(f, np.array([10.0, 20.0]), 88.0 + f, fixes=f)
    assert car.settled and car.speed_kmh == pytest.approx(float(np.median([94.0, 95.0, 96.0, 97.0])))
    assert len(car.frames) == len(car.pos_x) == len(car.pos_y) == 9


def test_a_track_that_never_settled_has_no_speed() -> None:
    young = CarTrack(cls="car", frames=[1, 2, 3], pos_x=[0.0] * 3, pos_y=[0.0] * 3, speeds_kmh=[113.0, 365.0, 425.0])
    assert young.speed_kmh is None
    young.settled = True
    assert young.speed_kmh == 365.0


def test_eval_scores_the_scene_against_truth(rear_end: tuple[Path, Path]) -> None:
    scene, out = rear_end
    res = _cli("eval", str(scene), str(out), "--json")
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    # Loose floors for one small scene; the suite benchmark measures the real figures.
    assert s["vehicle_recall"] >= 0.5
    assert s["speed_abs_kmh"]["median"] < 3.0
    assert s["distance_rel_along"]["mean"] < 0.02
    assert s["speed_car_abs_kmh"]["n"] >= 1 and s["speed_car_abs_kmh"]["median"] < 5.0
    # Against the true speed over the car's own frames: one figure a car, as the whole-run mean's.
    assert s["speed_car_own_abs_kmh"]["n"] == s["speed_car_abs_kmh"]["n"]
    assert s["speed_car_own_abs_kmh"]["median"] < 5.0
    assert s["crashes"] == 1 and s["crashes_detected"] + s["crashes_predicted"] >= 1
    assert (out / "speed_error_hist.png").stat().st_size > 1000


def test_analyze_rejects_bad_input_clearly(tmp_path: Path, rear_end: tuple[Path, Path]) -> None:
    scene, _ = rear_end

    def analyze(video: Path, cal: Path, *extra: str):
        return _cli("analyze", str(video), "-c", str(cal), "-o", str(tmp_path), *extra)

    res = analyze(tmp_path / "missing.mp4", scene / "calibration.json")
    assert res.returncode == 2 and "does not exist" in res.stderr
    bad_cal = tmp_path / "cal.json"
    bad_cal.write_text(json.dumps({"vp1": [10, 10], "vp2": [20, 10], "pp": [480, 270], "scale": 1}))
    res = analyze(scene / "video.mp4", bad_cal)
    assert res.returncode == 2 and ">= 0" in res.stderr
    res = analyze(scene / "video.mp4", scene / "calibration.json", "--detector", "onnx")
    assert res.returncode == 2 and "--model" in res.stderr
    res = analyze(scene / "video.mp4", scene / "calibration.json", "--roi", "[[1,2]]")
    assert res.returncode == 2 and "polygon" in res.stderr
    # a calibration made on other frames than the video's (960x540): declared, or by its principal point
    other = json.loads((scene / "calibration.json").read_text())
    bad_cal.write_text(json.dumps({**other, "image_size": [1920, 1080]}))
    res = analyze(scene / "video.mp4", bad_cal)
    assert res.returncode == 2 and "is for 1920x1080 images but the frames are 960x540" in res.stderr
    bad_cal.write_text(json.dumps({**other, "pp": [1500.0, 800.0]}))
    res = analyze(scene / "video.mp4", bad_cal)
    assert res.returncode == 2 and "lies outside the 960x540 frame" in res.stderr


def test_analyze_refuses_outputs_it_cannot_write_before_any_work(tmp_path: Path, rear_end: tuple[Path, Path]) -> None:
    """An output folder or annotated video that cannot be written is an error at once (exit 2, no traceback),
    not a traceback after decoding, nor a run that reports success without the asked-for video."""
    scene, _ = rear_end
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")

    def analyze(*extra: str):
        return _cli("analyze", str(scene / "video.mp4"), "-c", str(scene / "lines.json"), "-q", *extra)

    for out in (blocker, blocker / "sub"):
        res = analyze("-o", str(out))
        assert res.returncode == 2, res.stderr
        assert f"cannot write the outputs into {out}" in res.stderr and f"{blocker} is a file" in res.stderr
        assert "Traceback" not in res.stderr
    out = tmp_path / "out"
    res = analyze("-o", str(out), "--annotated", str(blocker / "ann.mp4"))
    assert res.returncode == 2 and "cannot write the annotated video" in res.stderr and "is a file" in res.stderr
    res = analyze("-o", str(out), "--annotated", str(tmp_path))  # a folder, not a video file
    assert res.returncode == 2 and "OpenCV could not open it" in res.stderr
    assert not (out / "states.jsonl").exists()  # refused before the first frame
    assert blocker.read_text() == "not a folder"
    # and where it can be written, the annotated video is there, with the outputs
    res = analyze("-o", str(out), "--annotated", str(out / "deep" / "ann.mp4"), "--max-frames", "5")
    assert res.returncode == 0, res.stderr
    cap = cv2.VideoCapture(str(out / "deep" / "ann.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    cap.release()
    assert len((out / "states.jsonl").read_text().splitlines()) == 5


def test_eval_refuses_an_analysis_of_another_video(tmp_path: Path, rear_end: tuple[Path, Path]) -> None:
    scene, _ = rear_end
    other = tmp_path / "other"
    render_scene(make_scene("steady", seed=5, duration=3.0, width=960, height=540), other, progress=False)
    out = tmp_path / "analyze"
    res = _cli("analyze", str(other / "video.mp4"), "-c", str(other / "calibration.json"), "-o", str(out), "-q")
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "timing.json").read_text())["video"] == {
        "name": "video.mp4",
        "bytes": (other / "video.mp4").stat().st_size,
    }
    res = _cli("eval", str(scene), str(out))
    assert res.returncode == 2 and "expected the analyze output of this scene" in res.stderr, res.stderr
    res = _cli("eval", str(tmp_path / "missing"), str(out))
    assert res.returncode == 2 and "does not exist" in res.stderr, res.stderr


def _states_file(out: Path, truth: SceneTruth, frames: dict[int, list[dict]]) -> Path:
    """A made-up analysis of ``truth``'s video in folder ``out``: its states.jsonl, one line a frame."""
    out.mkdir()
    with (out / "states.jsonl").open("w") as fh:
        for f in range(round(truth.duration_s * truth.fps)):
            fh.write(json.dumps({"frame": f, "t": f / truth.fps, "vehicles": frames.get(f, [])}) + "\n")
    return out


def test_eval_reports_the_signed_range_and_speed_bias(tmp_path: Path, rear_end: tuple[Path, Path]) -> None:
    """An analysis that places every vehicle 2 % too close to the camera, with footprints 0.5 m too long
    and speeds 2 % too low (what a range that shrinks by 2 % gives), is scored as exactly that."""
    from service.evaluation import range_bias, score_scene, summarise
    from service.synth.truth import load_truth

    scene, _ = rear_end
    truth = load_truth(scene)
    frames: dict[int, list[dict]] = {}
    for v in truth.vehicles:
        for k, f in enumerate(v.frame):
            fp = np.asarray(v.footprint_m[k], dtype=float)
            x0 = fp[:, 0].min()
            fp[:, 0] = x0 + (fp[:, 0] - x0) * (np.ptp(fp[:, 0]) + 0.5) / np.ptp(fp[:, 0])
            fp[:, 0] += 0.98 * v.x_m[k] - fp[:, 0].mean()
            frames.setdefault(f, []).append(
                {
                    "id": v.id,
                    "x_m": 0.98 * v.x_m[k],
                    "y_m": v.y_m[k],
                    "speed_kmh": 0.98 * v.speed_kmh[k],
                    "footprint_m": fp.tolist(),
                }
            )
    out = _states_file(tmp_path / "biased", truth, frames)
    # two conflict alerts: the pair that crashes, 0.5 s before it does, and two vehicles 40 m or more apart
    col = truth.collisions[0]
    far = _far_pair(truth)
    alerts = [
        {"id": "c1", "type": "conflict", "frame": 0, "t": col.t - 0.5, "vehicles": sorted(col.vehicles)},
        {"id": "c2", "type": "conflict", "frame": 0, "t": far[2], "vehicles": [far[0].id, far[1].id]},
        # a crash predicted between the far pair 10 s after the true crash: at its site, about no true crash
        {"id": "p1", "type": "crash_predicted", "frame": 0, "t": col.t + 10.0, "vehicles": [far[0].id, far[1].id]},
    ]
    for a in alerts:
        a.update(location_m=[0.0, 0.0], severity=0.5, measures={})
    (out / "alerts.jsonl").write_text("".join(json.dumps(a) + "\n" for a in alerts))
    s = summarise([score_scene(scene, out)])
    assert s["conflicts"] == 2 and s["conflicts_confirmed"] == 1
    assert s["false_crash_alerts"] == 0 and s["crash_site_alerts"] == 1
    assert s["range_bias"]["scale"] == pytest.approx(-0.02, abs=1e-3)
    bands = [b for b in s["range_bias"]["bands"] if b["n"]]
    assert len(bands) >= 2
    for b in bands:
        assert b["length_m"] == pytest.approx(0.5, abs=1e-6)
        far = b["to_m"] if b["to_m"] is not None else 200.0
        assert -0.02 * far - 1e-9 <= b["range_m"] <= -0.02 * b["from_m"] + 1e-9
    speeds = np.array([x for v in truth.vehicles for x in v.speed_kmh])
    assert s["speed_signed_kmh"]["mean"] < 0 and s["speed_signed_kmh"]["mean"] >= -0.02 * speeds.max()
    assert range_bias([])["scale"] is None and all(b["n"] == 0 for b in range_bias([])["bands"])


def test_eval_confirms_a_conflict_only_between_vehicles_in_conflict_in_the_truth(rear_end: tuple[Path, Path]) -> None:
    from service.danger_config import DangerConfig
    from service.evaluation import truth_conflict
    from service.synth.truth import load_truth

    scene, _ = rear_end
    truth = load_truth(scene)
    by_id = {v.id: v for v in truth.vehicles}
    cfg = DangerConfig()
    col = truth.collisions[0]
    a, b = (by_id[i] for i in col.vehicles)
    assert truth_conflict(a, b, col.t - 0.5, truth.fps, cfg)  # closing in, just before they hit
    far = _far_pair(truth)
    assert not truth_conflict(far[0], far[1], far[2], truth.fps, cfg)


def test_eval_lists_the_missed_vehicles_and_why(tmp_path: Path, rear_end: tuple[Path, Path]) -> None:
    """An analysis that reports every vehicle of the truth exactly, but one never, and another under a new
    track id every 10 frames, misses just those two: the first with no estimate near it, the second
    estimated all along but on no one track for half its measurable time."""
    from service.evaluation import score_scene, summarise
    from service.synth.truth import load_truth

    scene, _ = rear_end
    truth = load_truth(scene)
    long_lived = sorted(truth.vehicles, key=lambda v: -len(v.frame))
    gone, split = long_lived[0], long_lived[1]
    frames: dict[int, list[dict]] = {}
    for v in truth.vehicles:
        if v.id == gone.id:
            continue
        for k, f in enumerate(v.frame):
            tid = 10_000 + 100 * v.id + k // 10 if v.id == split.id else v.id
            e = {"id": tid, "x_m": v.x_m[k], "y_m": v.y_m[k], "speed_kmh": v.speed_kmh[k]}
            frames.setdefault(f, []).append(e)
    out = _states_file(tmp_path / "two_missed", truth, frames)
    (out / "alerts.jsonl").write_text("")
    sc = score_scene(scene, out)
    assert sc.n_truth - sc.n_recalled == 2
    why = {m["id"]: m for m in sc.missed}
    assert set(why) == {gone.id, split.id}
    assert why[gone.id]["reason"] == "not_estimated" and why[gone.id]["near_fraction"] == 0.0
    assert why[gone.id]["tracks"] == []
    assert why[split.id]["reason"] == "fragmented" and why[split.id]["near_fraction"] == 1.0
    assert 1 <= len(why[split.id]["tracks"]) <= 3 and all(t["cover"] < 0.5 for t in why[split.id]["tracks"])
    assert why[split.id]["measurable_frames"] >= 10 and why[split.id]["frames"][0] <= why[split.id]["frames"][1]
    s = summarise([sc])
    assert (s["missed"], s["missed_not_estimated"], s["missed_fragmented"]) == (2, 1, 1)
    assert s["per_scene"][0]["missed"] == sc.missed


def _far_pair(truth: SceneTruth) -> tuple[VehicleTruth, VehicleTruth, float]:
    """Two vehicles that share frames but never come within 40 m of each other, and a time they share."""
    for v in truth.vehicles:
        for w in truth.vehicles:
            common = sorted(set(v.frame) & set(w.frame))
            if v.id < w.id and len(common) > 50:
                d = [
                    np.hypot(v.x_m[v.index_of(f)] - w.x_m[w.index_of(f)], v.y_m[v.index_of(f)] - w.y_m[w.index_of(f)])
                    for f in common
                ]
                if min(d) > 40.0:
                    return v, w, common[len(common) // 2] / truth.fps
    raise AssertionError("no two vehicles of the scene stay 40 m apart")


def test_eval_counts_the_crashes_and_stops_the_camera_could_see() -> None:
    from service.evaluation import SceneScore, seen_during, summarise

    # Whole in the first frame, a sliver in the second, hidden after.
    v = VehicleTruth.model_validate(
        {
            "id": 1,
            "class": "car",
            "kind": "car",
            "length_m": 4.5,
            "width_m": 1.8,
            "height_m": 1.5,
            "colour_bgr": (0, 0, 0),
            "frame": [0, 1, 2],
            "t": [0.0, 0.04, 0.08],
            "fully_visible": [True, False, False],
            "visible_frac": [1.0, 0.3, 0.0],
        }
    )
    assert seen_during(v, 0.0, 0.04) and not seen_during(v, 0.04, 1.0)
    assert seen_during(v, 0.04, 1.0, whole=False) and not seen_during(v, 0.08, 1.0, whole=False)

    crash = {"t": 1.0, "type": "rear_end", "predicted": False, "lead_time_s": None, "detected": True}
    stop = {"id": 1, "reason": "crash", "latency_s": 2.0}
    sc = SceneScore(scene="x", duration_s=10.0)
    sc.crashes = [{**crash, "in_view": True, "predicted": True, "lead_time_s": 0.6}, {**crash, "in_view": False}]
    sc.stopped = [
        {**stop, "in_view": True, "visible_frac": 0.9},
        {**stop, "in_view": True, "latency_s": None, "visible_frac": 0.6},
        {**stop, "in_view": False, "visible_frac": 0.0},
        {**stop, "in_view": True, "visible_frac": 0.3},  # behind the other wreck, yet reported
    ]
    s = summarise([sc])
    assert (s["crashes"], s["crashes_in_view"], s["crashes_in_view_predicted"]) == (2, 1, 1)
    assert (s["stopped_vehicles"], s["stopped_in_view"], s["stopped_in_view_reported_within_5s"]) == (4, 3, 2)
    assert s["stopped_reported_within_5s"] == 3
    assert (s["stopped_half_visible"], s["stopped_half_visible_reported_within_5s"]) == (2, 1)


@pytest.mark.parametrize(
    ("flag", "good", "bad"),
    [
        (
            "--threshold",
            ["crash_measure=collision", "ttc_s=2.0"],
            [
                ("ttc=2", "ttc: Extra inputs are not permitted"),
                ("crash_measure=peak", "crash_measure: Input should be 'cell' or 'collision'"),
                ("ttc_s=-1", "ttc_s: Input should be greater than 0"),
                ("ttc_s", "--threshold expects KEY=VALUE"),
            ],
        ),
        (
            "--appearance-option",
            ["shares=true", "max_unexplained=0.1"],
            [
                ("share=true", "unknown share; expected one of"),
                ("max_unexplained=2", "max_unexplained must be a fraction in [0, 1]"),
                ("shares", "--appearance-option expects KEY=VALUE"),
            ],
        ),
    ],
    ids=["danger thresholds", "appearance knobs"],
)
def test_knobs_are_set_on_the_command_line(
    rear_end: tuple[Path, Path], tmp_path: Path, flag: str, good: list[str], bad: list[tuple[str, str]]
) -> None:
    scene, _ = rear_end
    video, cal = str(scene / "video.mp4"), str(scene / "lines.json")
    res = _cli("analyze", video, "-c", cal, "-o", str(tmp_path / "a"), "-q", "--max-frames", "20",
               *[arg for kv in good for arg in (flag, kv)])  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1])["frames"] == 20
    # A misspelt name, a wrong value and a malformed option are refused before any frame is read,
    # saying what was wrong, and nothing is written.
    for kv, said in bad:
        res = _cli("analyze", video, "-c", cal, "-o", str(tmp_path / "b"), "-q", flag, kv)
        assert res.returncode == 2 and said in res.stderr, (kv, res.stderr)
    assert not (tmp_path / "b").exists()
