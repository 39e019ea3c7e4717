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
    for bad in ({"max_points": 10, "min_points": 30}, {"iterations": 0}, {"huber_k": 0.0}, {"blur_sigma_px": -1.0}):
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
