"""The synthetic world: determinism, truth consistency, scripted events, video, CLI, suite."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from crashcast.cli import app
from service.calibration_file import load_calibration
from service.gaps import quad_distance
from service.geometry import image_to_road
from service.synth import SCENES, SceneError, load_truth, make_scene, render_scene
from service.synth.suite import CAMERAS, HOLDOUT, HOLDOUT_CAMERAS, RETIRED_HOLDOUT_SEEDS, SUITE
from service.synth.truth import SceneTruth

SMALL = {"width": 320, "height": 180}


def read_frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, SceneTruth]]:
    """Every preset rendered once, small and short (the crash at mid-scene)."""
    out = {}
    for name in SCENES:
        d = tmp_path_factory.mktemp(name)
        render_scene(make_scene(name, seed=7, duration=8.0, **SMALL), d, progress=False)
        out[name] = (d, load_truth(d))
    return out


def world_box(truth: SceneTruth, v, k: int) -> np.ndarray:
    """World corners (8,3) of vehicle v at series index k, from the truth's road frame."""
    sx, sy = truth.camera.road_signs
    fp = np.asarray(v.footprint_m[k]) * np.array([sx, sy])  # road frame -> world (its own inverse)
    box = np.zeros((8, 3))
    box[:4, :2] = fp
    box[4:, :2] = fp
    box[4:, 2] = v.height_m
    return box


def camera_of(truth: SceneTruth):
    from service.synth.camera import SynthCamera

    c = truth.camera
    return SynthCamera(c.height_m, c.pitch_deg, c.yaw_deg, c.roll_deg, c.fov_deg, c.width, c.height, tuple(c.pp))


# -- determinism ----------------------------------------------------------------------
def test_same_seed_same_scene_and_other_seed_other_scene(tmp_path: Path) -> None:
    for d, seed in ((tmp_path / "a", 3), (tmp_path / "b", 3), (tmp_path / "c", 4)):
        render_scene(make_scene("steady", seed=seed, duration=2.0, width=240, height=136), d, progress=False)
    ta, tb, tc = ((tmp_path / x / "truth.json").read_text() for x in "abc")
    assert ta == tb
    assert ta != tc
    fa, fb = read_frames(tmp_path / "a" / "video.mp4"), read_frames(tmp_path / "b" / "video.mp4")
    assert len(fa) == len(fb) == 50
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb, strict=True))
    for name in ("calibration.json", "lines.json"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()


# -- video and files ------------------------------------------------------------------
def test_video_has_the_promised_frames_and_size(scenes) -> None:
    d, truth = scenes["steady"]
    frames = read_frames(d / "video.mp4")
    assert len(frames) == truth.n_frames == 200
    assert frames[0].shape == (180, 320, 3)
    assert truth.image_size == (320, 180)
    # the vehicles are drawn: frames differ over time where the traffic is
    assert np.abs(frames[0].astype(int) - frames[100].astype(int)).max() > 50


def test_calibration_files_load_and_match_the_camera(scenes) -> None:
    d, truth = scenes["steady"]
    exact = load_calibration(d / "calibration.json")
    assert exact.camera_height_m == pytest.approx(truth.camera.height_m, rel=1e-9)
    assert exact.focal == pytest.approx(truth.camera.focal_px, rel=1e-9)
    raw = json.loads((d / "calibration.json").read_text())
    assert set(raw) >= {"vp1", "vp2", "pp", "scale", "focal", "image_size"}
    lines = json.loads((d / "lines.json").read_text())
    assert len(lines["lines_u"]) >= 2 and len(lines["lines_v"]) >= 2
    assert lines["reference"]["distance_m"] > 0
    noisy = load_calibration(d / "lines.json")
    assert noisy.camera_height_m == pytest.approx(truth.camera.height_m, rel=0.05)


# -- truth consistency ----------------------------------------------------------------
@pytest.mark.parametrize("name", ["steady", "rear_end", "sideswipe", "lowlight"])
def test_box3d_is_the_camera_projection_of_the_truth_box(scenes, name: str) -> None:
    _, truth = scenes[name]
    cam = camera_of(truth)
    cal = cam.calibration()
    checked = 0
    for v in truth.vehicles:
        for k in range(0, len(v.frame), 7):
            if v.box3d_px[k] is None:
                continue
            box = world_box(truth, v, k)
            np.testing.assert_allclose(np.asarray(v.box3d_px[k]), cam.project(box), atol=1e-3)
            # crashcast's geometry maps the bottom corners back onto the truth footprint
            far = max(1.0, float(np.hypot(v.x_m[k], v.y_m[k])) / 50.0)  # footprints are rounded to 10 um
            np.testing.assert_allclose(
                image_to_road(cal, np.asarray(v.box3d_px[k][:4])), v.footprint_m[k], atol=1e-4 * far
            )
            centre = np.mean(v.footprint_m[k], axis=0)
            assert centre == pytest.approx([v.x_m[k], v.y_m[k]], abs=1e-4)
            checked += 1
    assert checked > 50


def test_visibility_fields_are_consistent(scenes) -> None:
    _, truth = scenes["following"]
    occluded = 0
    for v in truth.vehicles:
        for k in range(len(v.frame)):
            x1, y1, x2, y2 = v.image_box[k]
            assert 0 <= x1 <= x2 <= 319 and 0 <= y1 <= y2 <= 179
            assert 0.0 <= v.visible_frac[k] <= 1.0
            if v.fully_visible[k]:
                assert v.visible_frac[k] == 1.0
            elif v.visible_frac[k] < 0.9:
                occluded += 1
    assert occluded > 0  # dense traffic: some vehicles hide others


def test_speed_matches_the_motion_of_the_footprint(scenes) -> None:
    _, truth = scenes["steady"]
    dt = 1.0 / truth.fps
    for v in truth.vehicles:
        if len(v.frame) < 3:
            continue
        f = np.asarray(v.frame)
        x, y, s = np.asarray(v.x_m), np.asarray(v.y_m), np.asarray(v.speed_kmh) / 3.6
        step = np.nonzero(np.diff(f) == 1)[0]
        moved = np.hypot(x[step + 1] - x[step], y[step + 1] - y[step]) / dt
        np.testing.assert_allclose(moved, (s[step] + s[step + 1]) / 2, atol=0.05)
        # the heading is the direction of travel
        h = np.radians(np.asarray(v.heading))
        fast = step[s[step] > 1.0]
        d = np.column_stack([x[fast + 1] - x[fast], y[fast + 1] - y[fast]])
        np.testing.assert_allclose(np.cos(h[fast]) * d[:, 1] - np.sin(h[fast]) * d[:, 0], 0.0, atol=0.01)


def test_classes_and_sizes_are_realistic(scenes) -> None:
    kinds = set()
    for _, truth in scenes.values():
        for v in truth.vehicles:
            kinds.add(v.kind)
            assert v.cls == ("truck" if v.kind == "truck" else "car")
            lo, hi = {"car": (3.9, 5.0), "van": (4.8, 6.0), "truck": (7.9, 12.1)}[v.kind]
            assert lo <= v.length_m <= hi
            assert 1.6 <= v.width_m <= 2.6 and 1.3 <= v.height_m <= 4.0
    assert kinds == {"car", "van", "truck"}


# -- scripted events ------------------------------------------------------------------
def _gaps(truth: SceneTruth, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    va, vb = truth.vehicle(a), truth.vehicle(b)
    common = sorted(set(va.frame) & set(vb.frame))
    fa = np.asarray([va.footprint_m[va.index_of(f)] for f in common])
    fb = np.asarray([vb.footprint_m[vb.index_of(f)] for f in common])
    return np.asarray(common), quad_distance(fa, fb)


@pytest.mark.parametrize("name", ["rear_end", "sideswipe"])
def test_crash_footprints_touch_at_the_collision_time_and_not_before(scenes, name: str) -> None:
    _, truth = scenes[name]
    assert len(truth.collisions) == 1
    c = truth.collisions[0]
    assert c.type == name
    assert 2.5 < c.t < 6.0  # scripted for mid-scene (4 s)
    assert c.frame == int(np.ceil(c.t * truth.fps))
    fa, fb = (np.asarray(q) for q in c.footprints_m)
    assert float(quad_distance(fa, fb)) < 1e-6  # touching at the contact instant
    frames, gaps = _gaps(truth, *c.vehicles)
    before = frames < c.t * truth.fps
    assert before.sum() > 10
    assert np.all(gaps[before] > 0.0)
    after = frames[~before]
    assert after[0] == c.frame
    assert gaps[~before][0] < 0.15  # still (almost) in contact one frame later
    # the contact point lies on both footprints
    assert float(quad_distance(np.repeat(np.asarray(c.location_m)[None], 4, 0), fa)) < 1e-6


@pytest.mark.parametrize("name", ["rear_end", "sideswipe"])
def test_after_the_crash_both_brake_hard_and_stop(scenes, name: str) -> None:
    _, truth = scenes[name]
    c = truth.collisions[0]
    stops = {s.id: s for s in truth.stopped}
    for vid in c.vehicles:
        v = truth.vehicle(vid)
        s = np.asarray(v.speed_kmh) / 3.6
        t = np.asarray(v.t)
        assert vid in stops and stops[vid].reason == "crash"
        assert stops[vid].t_stop > c.t
        # deceleration between the first frame after contact and the stop
        k = int(np.searchsorted(t, c.t + 0.05))
        decel = s[k] / (stops[vid].t_stop - t[k])
        assert 5.5 <= decel <= 9.5
        assert np.all(s[t > stops[vid].t_stop + 1e-6] == 0.0)


def test_stopped_vehicle_stands_still_in_a_live_lane_and_traffic_passes(scenes) -> None:
    _, truth = scenes["stopped"]
    assert truth.collisions == []
    (stop,) = truth.stopped
    assert stop.reason == "breakdown"
    v = truth.vehicle(stop.id)
    t = np.asarray(v.t)
    after = t > stop.t_stop + 1e-6
    assert after.sum() > 20
    assert np.all(np.asarray(v.speed_kmh)[after] == 0.0)
    assert np.ptp(np.asarray(v.x_m)[after]) == 0.0 and np.ptp(np.asarray(v.y_m)[after]) == 0.0
    lane = v.lane[-1]
    # others in its direction keep moving past it (in the other lane)
    passing = 0
    for o in truth.vehicles:
        if o.id == stop.id:
            continue
        ks = [k for k, tt in enumerate(o.t) if tt > stop.t_stop]
        if any(o.speed_kmh[k] > 30 and o.lane[k] != lane for k in ks):
            passing += 1
    assert passing >= 3


@pytest.mark.parametrize("name", ["steady", "following", "lowlight"])
def test_ordinary_traffic_has_no_crash(scenes, name: str) -> None:
    _, truth = scenes[name]
    assert truth.collisions == []
    assert truth.stopped == []
    assert len(truth.vehicles) >= 8
    # traffic both ways
    assert {ln.direction for ln in truth.lanes} == {1, -1}
    dirs = {np.sign(np.cos(np.radians(v.heading[0]))) for v in truth.vehicles}
    assert dirs == {1.0, -1.0}


def test_lowlight_is_dark(scenes) -> None:
    day = read_frames(scenes["steady"][0] / "video.mp4")[120]
    night = read_frames(scenes["lowlight"][0] / "video.mp4")[120]
    assert night.mean() < 0.35 * day.mean()


# -- CLI ------------------------------------------------------------------------------
runner = CliRunner()


def test_cli_synth_writes_all_outputs(tmp_path: Path) -> None:
    out = tmp_path / "s"
    args = ["synth", "steady", "--out", str(out), "--duration", "1", "--width", "160", "--height", "90"]
    args += ["--camera-height", "8", "--pitch", "12", "--yaw", "-25", "--roll", "2", "--fov", "70", "--quiet"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert {p.name for p in out.iterdir()} >= {"video.mp4", "calibration.json", "lines.json", "truth.json"}
    truth = load_truth(out)
    assert truth.camera.height_m == 8 and truth.camera.yaw_deg == -25 and truth.n_frames == 25
    assert json.loads(res.stdout)["frames"] == 25


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["synth", "crash"], "unknown scene"),
        (["synth", "steady", "--yaw", "0"], "along the road"),
        (["synth", "steady", "--yaw", "90"], "across the road"),
        (["synth", "steady", "--pitch", "-5"], "pitch_deg"),
        (["synth", "steady", "--fps", "0"], "fps"),
        (["synth", "steady", "--duration", "-2"], "duration"),
        (["synth", "steady", "--width", "4"], "width"),
        (["synth-suite", "--only", "nope"], "unknown suite scene"),
    ],
)
def test_cli_bad_arguments_get_clear_errors(tmp_path: Path, args: list[str], needle: str) -> None:
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "x")])
    assert res.exit_code == 2
    assert needle in res.output


def test_make_scene_rejects_unknown_overrides() -> None:
    with pytest.raises(SceneError, match="override"):
        make_scene("steady", colour="red")
    with pytest.raises(SceneError, match="event_heading"):
        make_scene("rear_end", event_heading="sideways")
    with pytest.raises(SceneError, match="event_time"):
        make_scene("rear_end", event_time=1.5)


# -- the evaluation suite -------------------------------------------------------------
def test_suite_covers_cameras_scene_types_and_directions() -> None:
    assert len(SUITE) >= 10
    assert {e.scene for e in SUITE} == set(SCENES)
    used = {e.camera for e in SUITE}
    assert len(used) >= 4
    cams = [CAMERAS[c] for c in used]
    assert all(6.0 <= c["height_m"] <= 15.0 for c in cams)
    assert len({c["pitch_deg"] for c in cams}) >= 4 and len({c["fov_deg"] for c in cams}) >= 3
    yaws = [np.sin(np.radians(c["yaw_deg"])) * np.sign(np.cos(np.radians(c["yaw_deg"]))) for c in cams]
    assert min(yaws) < 0 < max(yaws)  # looking to both sides of the road
    assert any(c["roll_deg"] != 0 for c in cams)
    headings = set()
    for e in SUITE:
        spec = e.spec()
        assert (spec.camera.width, spec.camera.height, spec.fps) == (1920, 1080, 25.0)
        if e.scene in ("rear_end", "sideswipe", "stopped"):
            headings.add(spec.event_heading)
    assert headings == {"going", "coming"}


def test_holdout_suite_is_other_cameras_and_seeds_of_every_scene_type() -> None:
    assert {e.scene for e in HOLDOUT} == set(SCENES)
    assert not {e.camera for e in HOLDOUT} & set(CAMERAS)  # no development camera ...
    assert not {tuple(c.values()) for c in HOLDOUT_CAMERAS.values()} & {tuple(c.values()) for c in CAMERAS.values()}
    assert not {e.seed for e in HOLDOUT} & {e.seed for e in SUITE}  # ... and no development seed
    assert not {e.seed for e in HOLDOUT} & set(RETIRED_HOLDOUT_SEEDS)  # nor one a decision was taken on
    assert not {e.name for e in HOLDOUT} & {e.name for e in SUITE}  # its results never mix with the suite's
    cams = list(HOLDOUT_CAMERAS.values())
    assert len({c["height_m"] for c in cams}) == len(cams) and len({c["yaw_deg"] > 0 for c in cams}) == 2
    headings = {e.spec().event_heading for e in HOLDOUT if e.scene in ("rear_end", "sideswipe", "stopped")}
    assert headings == {"going", "coming"}


def test_holdout_is_rendered_on_request(tmp_path: Path) -> None:
    from service.synth.suite import render_suite

    rows = render_suite(tmp_path, only=["steady_poleleft"], width=160, height=90, progress=False, holdout=True)
    assert [r["name"] for r in rows] == ["steady_poleleft"]
    assert rows[0]["camera_params"] == HOLDOUT_CAMERAS["pole_left"]
    assert (tmp_path / "steady_poleleft" / "truth.json").exists()
    with pytest.raises(ValueError, match="unknown suite scene"):
        render_suite(tmp_path, only=["steady_gantry"], holdout=True)  # a development scene is not held out


def test_suite_scenes_build_with_their_events_in_time() -> None:
    from service.synth.scenes import build_world

    for e in (*SUITE, *HOLDOUT):
        world = build_world(e.spec(width=480, height=270))
        assert world.agents, e.name


# -- the road grid overlay ------------------------------------------------------------
def test_road_grid_is_drawn_on_the_road_plane() -> None:
    from service.geometry import road_to_image
    from service.overlay import draw_road_grid
    from service.synth.camera import SynthCamera
    from service.synth.road import default_road_offset

    cam = SynthCamera(10.0, 15.0, 20.0, 0.0, 60.0, 640, 360)
    cal = cam.calibration()
    y0 = float(np.floor(cam.world_to_road(np.array([0.0, default_road_offset(cam)]))[1]))
    extent = ((10.0, 40.0), (y0 - 5.0, y0 + 5.0))
    black = np.zeros((360, 640, 3), np.uint8)
    out = draw_road_grid(black, cal, step_m=1.0, major_m=5.0, extent=extent, labels=False)
    assert black.max() == 0  # the input is not modified
    # every grid crossing is painted where crashcast's projection puts it ...
    crossings = np.array([[x, y] for x in range(12, 39, 3) for y in np.arange(y0 - 4, y0 + 5, 2.0)])
    for u, v in np.round(road_to_image(cal, crossings)).astype(int):
        if 0 <= u < 640 and 0 <= v < 360:
            assert out[v, u].max() > 60
    # ... cell centres near the camera stay dark, and nothing is drawn beyond the extent
    centres = np.array([[x + 0.5, y + 0.5] for x in range(10, 16) for y in np.arange(y0 - 4, y0 + 4, 1.0)])
    uv = np.round(road_to_image(cal, centres)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 360)
    assert ok.sum() > 10 and all(out[v, u].max() < 40 for u, v in uv[ok])
    u, v = np.round(road_to_image(cal, np.array([[70.0, y0]]))[0]).astype(int)
    assert out[max(v - 2, 0) : v + 3, max(u - 2, 0) : u + 3].max() == 0
    with pytest.raises(ValueError, match="step_m"):
        draw_road_grid(black, cal, step_m=0.0)
