"""The appearance shift (`service.appearance_motion`) and its use by the kinematics (`update_shift`)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from service.appearance_motion import (
    AppearanceConfig,
    alignment_image,
    box_surface_points,
    road_shifts,
    silhouette_samples,
    unexplained_fraction,
)
from service.box3d import boxes3d_from_contours, road_corners_m
from service.calibration_file import load_calibration
from service.geometry import image_to_road, road_to_image
from service.kinematics import RoadKinematics
from service.synth.render import render_scene
from service.synth.scenes import make_scene
from service.synth.truth import load_truth
from service.video import frames


@pytest.fixture(scope="module")
def steady(tmp_path_factory: pytest.TempPathFactory) -> Path:
    scene = tmp_path_factory.mktemp("appearance") / "steady"
    render_scene(make_scene("steady", seed=21, duration=3.0, width=960, height=540), scene, progress=False)
    return scene


def _frames(scene: Path) -> list[np.ndarray]:
    _, it = frames(scene / "video.mp4")
    return [frame for _, _, frame, *_ in it]


def _overlapped(truth, v, f: int) -> bool:  # noqa: ANN001
    """Whether another vehicle's image box touches ``v``'s in frame ``f`` (one may hide part of the other)."""
    a = np.asarray(v.image_box[v.frame.index(f)], dtype=float)
    for o in truth.vehicles:
        if o.id != v.id and f in o.frame:
            b = np.asarray(o.image_box[o.frame.index(f)], dtype=float)
            if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                return True
    return False


def test_box_surface_points_lie_on_the_box_and_project_back_to_their_pixels(steady: Path) -> None:
    cal = load_calibration(steady / "calibration.json")
    truth = load_truth(steady)
    v = max(truth.vehicles, key=lambda v: sum(v.fully_visible))
    k = int(np.flatnonzero(v.fully_visible)[0])
    corners = np.asarray(v.box3d_px[k], dtype=float)
    hull = cv2.convexHull(corners.astype(np.float32)).reshape(-1, 2)
    box = boxes3d_from_contours([hull], cal)[0][0]
    corners_m = road_corners_m(cal, box.bounds[None])[0]
    pts = silhouette_samples(hull, 200, (960, 540))
    assert 30 <= len(pts) <= 260
    xyz = box_surface_points(cal, corners_m, pts)
    assert np.isfinite(xyz).all()  # every pixel inside the silhouette is on the box
    np.testing.assert_allclose(road_to_image(cal, xyz), pts, atol=1e-6)
    lo, hi = corners_m.min(axis=0), corners_m.max(axis=0)
    assert np.all(xyz >= lo - 1e-6) and np.all(xyz <= hi + 1e-6)
    on_face = np.isclose(xyz, lo, atol=1e-6) | np.isclose(xyz, hi, atol=1e-6)
    assert on_face.any(axis=1).all()  # on a face, not inside
    # A ray that misses the box has no point.
    assert np.isnan(box_surface_points(cal, corners_m, np.array([[2.0, 2.0]]))).all()


def test_rendered_vehicles_shift_is_measured_to_centimetres(steady: Path) -> None:
    """Between consecutive frames of the rendered video (H.264), every whole, unoccluded vehicle's road shift
    within 80 m from its appearance, started from the two fixes' difference, against the truth's:
    centimetres, where the fixes' own difference is off by decimetres."""
    cal = load_calibration(steady / "calibration.json")
    truth = load_truth(steady)
    frames = _frames(steady)
    cfg = AppearanceConfig()
    images = [alignment_image(f, cfg.blur_sigma_px) for f in frames]
    rng = np.random.default_rng(3)
    err_app, err_fix = [], []
    n_ok = n_all = 0
    for f in range(1, len(frames)):
        pts, pts_m, owner, start, want = [], [], [], [], []
        for v in truth.vehicles:
            if f not in v.frame or f - 1 not in v.frame:
                continue
            k = v.frame.index(f)
            if not (v.fully_visible[k] and v.fully_visible[k - 1]) or _overlapped(truth, v, f - 1):
                continue
            if abs(v.x_m[k]) > 80.0:  # (at 960x540 a car beyond is a few pixels: no texture to align)
                continue
            hull = cv2.convexHull(np.asarray(v.box3d_px[k - 1], np.float32)).reshape(-1, 2)
            box = boxes3d_from_contours([hull], cal)[0][0]
            px = silhouette_samples(hull, cfg.max_points, (960, 540))
            xyz = box_surface_points(cal, road_corners_m(cal, box.bounds[None])[0], px)
            good = np.isfinite(xyz).all(axis=1)
            if good.sum() < cfg.min_points:
                continue
            true_shift = np.array([v.x_m[k] - v.x_m[k - 1], v.y_m[k] - v.y_m[k - 1]])
            # fixes as a detector gives them: the true centres off by box noise (0.3 m along, 0.1 across)
            noisy = true_shift + rng.normal(0.0, [0.3, 0.1])
            pts.append(px[good])
            pts_m.append(xyz[good])
            owner.append(np.full(good.sum(), len(start)))
            start.append(noisy)
            want.append(true_shift)
        if not start:
            continue
        shift, cov, ok = road_shifts(
            cal, images[f - 1], images[f], np.concatenate(pts), np.concatenate(pts_m), np.concatenate(owner),
            np.array(start), cfg,
        )  # fmt: skip
        n_ok += int(ok.sum())
        n_all += len(ok)
        assert np.all(np.isfinite(cov[ok])) and np.all(np.linalg.eigvalsh(cov[ok]) > 0)
        err_app += list(np.hypot(*(shift[ok] - np.array(want)[ok]).T))
        err_fix += list(np.hypot(*(np.array(start) - np.array(want)).T))
    assert len(err_app) >= 40 and n_ok >= 0.85 * n_all, (n_ok, n_all)
    assert np.median(err_app) < 0.04, np.median(err_app)
    assert np.median(err_app) < np.median(err_fix) / 5, (np.median(err_app), np.median(err_fix))


def test_update_shift_sharpens_the_velocity_and_bounds_an_outliers_pull() -> None:
    rng = np.random.default_rng(5)
    dt, v_true = 0.04, np.array([-22.0, 0.0])
    plain, shifted = RoadKinematics(), RoadKinematics()
    errs: dict[str, list[float]] = {"plain": [], "shifted": []}
    for n in range(60):
        t = n * dt
        true = np.array([120.0, 8.0]) + v_true * t
        fix = true + rng.normal(0.0, [0.6, 0.1])
        for kin in (plain, shifted):
            kin.update([7], t, fix[None], meas_std=np.array([[0.6, 0.1]]))
        if n:
            shift = v_true * dt + rng.normal(0.0, 0.01, 2)
            shifted.update_shift([7], shift[None], np.diag([1e-4, 1e-4])[None], dt)
        if n >= 20:
            for name, kin in (("plain", plain), ("shifted", shifted)):
                errs[name].append(abs(float(kin.state([7]).speed[0]) - 22.0) * 3.6)
    mean = {k: float(np.mean(x)) for k, x in errs.items()}
    assert mean["shifted"] < 0.5 and mean["shifted"] < mean["plain"] / 2, mean
    # Another vehicle's motion (a blob that took in a standing car: no shift at all) pulls the velocity
    # only as far as the gate lets an outlier (a few of its own sigmas), not onto the standing car's.
    t = 60 * dt
    fix = np.array([120.0, 8.0]) + v_true * t
    shifted.update([7], t, fix[None], meas_std=np.array([[0.6, 0.1]]))
    shifted.update_shift([7], np.zeros((1, 2)), np.diag([1e-4, 1e-4])[None], dt)
    assert abs(float(shifted.state([7]).speed[0]) * 3.6 - 79.2) < 3.0


def test_update_shift_refuses_bad_input() -> None:
    kin = RoadKinematics()
    kin.update([1, 2], 0.0, np.array([[10.0, 1.0], [20.0, 4.0]]))
    kin.update([1], 0.04, np.array([[10.8, 1.0]]))
    cov = np.diag([1e-4, 1e-4])[None]
    with pytest.raises(ValueError, match="expected shift"):
        kin.update_shift([1], np.zeros((2, 2)), cov, 0.04)
    with pytest.raises(ValueError, match="finite"):
        kin.update_shift([1], np.array([[np.nan, 0.0]]), cov, 0.04)
    with pytest.raises(ValueError, match="finite"):
        kin.update_shift([1], np.zeros((1, 2)), cov, 0.0)
    with pytest.raises(ValueError, match="its fix at the clock"):
        kin.update_shift([2], np.zeros((1, 2)), cov, 0.04)  # vehicle 2 had no fix at 0.04 s


def test_a_whole_image_pair_without_texture_gives_no_shift(steady: Path) -> None:
    cal = load_calibration(steady / "calibration.json")
    flat = np.full((540, 960), 100.0, np.float32)
    truth = load_truth(steady)
    v = max(truth.vehicles, key=lambda v: sum(v.fully_visible))
    k = int(np.flatnonzero(v.fully_visible)[0])
    hull = cv2.convexHull(np.asarray(v.box3d_px[k], np.float32)).reshape(-1, 2)
    box = boxes3d_from_contours([hull], cal)[0][0]
    px = silhouette_samples(hull, 200, (960, 540))
    xyz = box_surface_points(cal, road_corners_m(cal, box.bounds[None])[0], px)
    good = np.isfinite(xyz).all(axis=1)
    _, cov, ok = road_shifts(cal, flat, flat, px[good], xyz[good], np.zeros(good.sum(), int), np.zeros((1, 2)))
    assert not ok[0] and np.isnan(cov[0]).all()
    centre = image_to_road(cal, box.corners[:4]).mean(axis=0)
    assert np.isfinite(centre).all()


def test_appearance_config_refuses_what_cannot_work() -> None:
    for bad in (
        {"max_points": 10, "min_points": 30},
        {"iterations": 0},
        {"huber_k": 0.0},
        {"blur_sigma_px": -1.0},
        {"max_unexplained": 1.5},
    ):
        with pytest.raises(ValueError, match="AppearanceConfig"):
            AppearanceConfig(**bad)


def test_box_surface_points_of_several_boxes_at_once_are_each_boxs(steady: Path) -> None:
    cal = load_calibration(steady / "calibration.json")
    truth = load_truth(steady)
    hulls, boxes = [], []
    for v in truth.vehicles:
        k = int(np.flatnonzero(v.fully_visible)[0]) if any(v.fully_visible) else None
        if k is None or len(hulls) == 3:
            continue
        hull = cv2.convexHull(np.asarray(v.box3d_px[k], np.float32)).reshape(-1, 2)
        hulls.append(hull)
        boxes.append(road_corners_m(cal, boxes3d_from_contours([hull], cal)[0][0].bounds[None])[0])
    px = [silhouette_samples(h, 100, (960, 540)) for h in hulls]
    owner = np.repeat(np.arange(len(px)), [len(p) for p in px])
    together = box_surface_points(cal, np.stack(boxes), np.concatenate(px), owner)
    alone = np.concatenate([box_surface_points(cal, b, p) for b, p in zip(boxes, px, strict=True)])
    np.testing.assert_array_equal(together, alone)


def test_a_share_of_a_blob_is_sampled_inside_its_box() -> None:
    # A blob of two vehicles side by side, 0..100 x 0..40 px; this one's box image is its left part.
    blob = np.array([[0, 0], [100, 0], [100, 40], [0, 40]], dtype=float)
    own = np.array([[-5, -5], [45, -5], [45, 45], [-5, 45]], dtype=float)
    pts = silhouette_samples(blob, 200, (640, 480), 1, within=own)
    assert len(pts) >= 100
    assert pts[:, 0].max() < 45 and pts[:, 0].min() >= 1 and pts[:, 1].min() >= 1 and pts[:, 1].max() <= 39
    whole = silhouette_samples(blob, 200, (640, 480), 1)
    assert whole[:, 0].max() > 90  # (the same outline without the box: all of it)


def test_the_unexplained_share_of_a_blob_is_what_no_known_box_covers() -> None:
    blob = np.array([[0, 0], [100, 0], [100, 40], [0, 40]], dtype=float)
    left = np.array([[-5, -5], [50, -5], [50, 45], [-5, 45]], dtype=float)
    right = np.array([[50, -5], [105, -5], [105, 45], [50, 45]], dtype=float)
    assert unexplained_fraction(blob, [left, right]) < 0.02  # two vehicles that are the whole blob
    assert 0.45 < unexplained_fraction(blob, [left]) < 0.55  # one more vehicle, unknown, in the right half
    assert unexplained_fraction(blob, []) == 1.0


@pytest.fixture(scope="module")
def following(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Dense traffic 0.6 s apart seen from a 7 m pole: cars merge in the image and enter it cut by its edge.
    scene = tmp_path_factory.mktemp("appearance") / "following"
    camera = {"height_m": 7.0, "pitch_deg": 10.0, "yaw_deg": -30.0, "roll_deg": 2.0, "fov_deg": 70.0}
    spec = make_scene("following", seed=5, duration=5.0, width=960, height=540, camera=camera)
    render_scene(spec, scene, progress=False)
    return scene


def test_with_shares_vehicles_measured_by_their_known_box_are_aligned_too(following: Path) -> None:
    # `shares`: a vehicle measured as its share of a merged blob (or one the frame's edge cuts) is placed by
    # its known box, and then aligned on its pixels inside that box, as a whole vehicle is on its outline.
    from service.detect.base import make_detector
    from service.pipeline import CameraPipeline, PipelineConfig

    cal = load_calibration(following / "calibration.json")
    truth = load_truth(following)
    errors: dict[bool, list[float]] = {False: [], True: []}
    for shares in (False, True):
        pipe = CameraPipeline(cal, make_detector("motion"), PipelineConfig(appearance=AppearanceConfig(shares=shares)))
        aligned = 0
        _, it = frames(following / "video.mp4")
        for f, t, frame, *_ in it:
            res = pipe.process(frame, t, f)
            for s in res.state.vehicles:
                rec = pipe.records[s.id]
                if not rec.measured or rec.whole:
                    continue
                aligned += rec.appearance is not None  # (samples for the next frame's shift)
                near = [(v, v.frame.index(f)) for v in truth.vehicles if f in v.frame]
                v, k = min(near, key=lambda vk: np.hypot(vk[0].x_m[vk[1]] - s.x_m, vk[0].y_m[vk[1]] - s.y_m))
                if s.speed_settled and np.hypot(v.x_m[k] - s.x_m, v.y_m[k] - s.y_m) < 2.0:
                    errors[shares].append(abs(s.speed_kmh - v.speed_kmh[k]))
        assert (aligned >= 10) if shares else (aligned == 0), aligned
    assert len(errors[True]) >= 10 and np.median(errors[True]) < 1.5, np.median(errors[True])
