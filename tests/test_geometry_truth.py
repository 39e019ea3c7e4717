"""crashcast's calibration and road-plane geometry against the synthetic world's exact truth.

`service.synth.camera.SynthCamera` is an explicit pinhole ``K [R | t]`` written without
`service.geometry`, so agreement here is agreement between two independent models.
Cameras are drawn broadly: heights 5-16 m, pitches 6-35 degrees, yaws to both sides and
looking both ways along the road, roll, fields of view 35-100 degrees, off-centre
principal points.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.calibration import CalibrationError
from service.calibration_file import calibration_from_dict
from service.geometry import image_to_road, road_distance, road_to_image
from service.synth.camera import CameraError, SynthCamera
from service.synth.road import RoadSpec, default_road_offset, line_groups, visible_x_range

W, H = 1920, 1080


def random_camera(rng: np.random.Generator, pitch: tuple[float, float] = (6.0, 35.0)) -> SynthCamera:
    yaw = float(rng.choice([-1, 1]) * rng.uniform(4.0, 75.0) + rng.choice([0.0, 180.0]))
    pp = None if rng.random() < 0.7 else (W / 2 + rng.uniform(-40, 40), H / 2 + rng.uniform(-30, 30))
    return SynthCamera(
        height_m=float(rng.uniform(5.0, 16.0)),
        pitch_deg=float(rng.uniform(*pitch)),
        yaw_deg=yaw,
        roll_deg=float(rng.uniform(-10.0, 10.0)),
        fov_deg=float(rng.uniform(35.0, 100.0)),
        width=W,
        height=H,
        pp=pp,
    )


def visible_ground(cam: SynthCamera, rng: np.random.Generator, n: int, max_dist: float = 150.0) -> np.ndarray:
    """World points (k,3) on the road plane that the camera sees, within max_dist."""
    uv = np.column_stack([rng.uniform(0, W - 1, 4 * n), rng.uniform(0, H - 1, 4 * n)])
    g = cam.image_to_ground(uv)
    ok = np.all(np.isfinite(g), axis=1) & (np.hypot(g[:, 0], g[:, 1]) < max_dist)
    g = g[ok][:n]
    return np.column_stack([g, np.zeros(len(g))])


def test_exact_calibration_reproduces_the_camera() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        cam = random_camera(rng)
        cal = cam.calibration()
        assert cal.focal == pytest.approx(cam.focal, rel=1e-9)
        assert cal.camera_height_m == pytest.approx(cam.height_m, rel=1e-9)
        np.testing.assert_allclose(cal.pp, cam.pp)
        # e_u / e_v are the world road axes seen in the camera frame, with positive z
        sx, sy = cam.road_signs
        np.testing.assert_allclose(cal.e_u, cam.R @ np.array([sx, 0.0, 0.0]), atol=1e-9)
        np.testing.assert_allclose(cal.e_v, cam.R @ np.array([0.0, sy, 0.0]), atol=1e-9)


def test_distances_from_exact_calibration_match_world_truth() -> None:
    rng = np.random.default_rng(2)
    worst = 0.0
    for _ in range(300):
        cam = random_camera(rng)
        cal = cam.calibration()
        P = visible_ground(cam, rng, 80)
        if len(P) < 20:
            continue
        a, b = P[: len(P) // 2], P[len(P) // 2 : 2 * (len(P) // 2)]
        truth = np.linalg.norm(a[:, :2] - b[:, :2], axis=1)
        keep = truth > 0.5
        d = road_distance(cal, np.column_stack([cam.project(a), cam.project(b)]))
        rel = np.abs(d[keep] - truth[keep]) / truth[keep]
        worst = max(worst, float(rel.max()))
    assert worst < 1e-3


def test_image_to_road_of_projected_truth_is_the_truth_road_frame() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        cam = random_camera(rng)
        cal = cam.calibration()
        P = visible_ground(cam, rng, 50)
        road = image_to_road(cal, cam.project(P))
        np.testing.assert_allclose(road, cam.world_to_road(P[:, :2]), atol=1e-6 * max(1.0, np.abs(P).max()))
        # and points above the road: crashcast's z is the height above it
        Q = P.copy()
        Q[:, 2] = rng.uniform(0.0, 4.0, len(Q))
        uv = road_to_image(cal, np.column_stack([cam.world_to_road(Q[:, :2]), Q[:, 2]]))
        np.testing.assert_allclose(uv, cam.project(Q), atol=1e-6)


def test_image_road_image_round_trip_within_a_hundredth_of_a_pixel() -> None:
    rng = np.random.default_rng(4)
    worst = 0.0
    for _ in range(300):
        cam = random_camera(rng)
        cal = cam.calibration()
        uv = np.column_stack([rng.uniform(0, W - 1, 400), rng.uniform(0, H - 1, 400)])
        road = image_to_road(cal, uv)
        ok = np.all(np.isfinite(road), axis=1) & (np.hypot(road[:, 0], road[:, 1]) < 2000)
        back = road_to_image(cal, road[ok])
        if ok.any():
            worst = max(worst, float(np.abs(back - uv[ok]).max()))
    assert worst < 0.01


def test_calibration_from_noisy_lines_measures_within_one_percent() -> None:
    """Line groups from the rendered markings, endpoints with 0.5 px noise (lines.json)."""
    rng = np.random.default_rng(5)
    per_camera, failed, tried = [], 0, 0
    while tried < 120:
        cam = random_camera(rng, pitch=(8.0, 30.0))
        road = RoadSpec(offset_y=default_road_offset(cam, float(rng.uniform(0.4, 0.8))), dash_phase_m=rng.uniform(0, 9))
        tried += 1
        try:
            cal = calibration_from_dict(line_groups(cam, road, rng, noise_px=0.5))
        except (CalibrationError, ValueError):
            failed += 1  # the road hardly seen (no dash pair, one joint): no calibration possible
            continue
        lo, hi = visible_x_range(cam, road, max_dist=60.0)
        P = np.column_stack([rng.uniform(lo, hi, 600), rng.uniform(road.y_min, road.y_max, 600), np.zeros(600)])
        uv = cam.project(P)
        ok = np.all((uv >= 0) & (uv <= [W - 1, H - 1]), axis=1) & (np.hypot(P[:, 0], P[:, 1]) < 60.0)
        P, uv = P[ok], uv[ok]
        n = len(P) // 2
        truth = np.linalg.norm(P[:n, :2] - P[n : 2 * n, :2], axis=1)
        keep = truth > 2.0
        if keep.sum() < 10:
            continue
        d = road_distance(cal, np.column_stack([uv[:n], uv[n : 2 * n]]))
        per_camera.append(float(np.mean(np.abs(d[keep] - truth[keep]) / truth[keep])))
    assert failed <= 0.1 * tried
    assert len(per_camera) >= 80
    assert np.mean(per_camera) < 0.01
    assert np.median(per_camera) < 0.006


def test_noise_free_lines_give_the_exact_calibration() -> None:
    rng = np.random.default_rng(6)
    for _ in range(30):
        cam = random_camera(rng, pitch=(10.0, 25.0))
        road = RoadSpec(offset_y=default_road_offset(cam))
        try:
            lg = line_groups(cam, road, rng, noise_px=0.0)
        except ValueError:
            continue
        if len(lg["lines_v"]) < 2 or "reference" not in lg:
            continue
        cal = calibration_from_dict(lg)
        assert cal.focal == pytest.approx(cam.focal, rel=1e-6)
        assert cal.camera_height_m == pytest.approx(cam.height_m, rel=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"yaw_deg": 0.0}, "along the road"),
        ({"yaw_deg": 90.0}, "across the road"),
        ({"yaw_deg": 180.0}, "along the road"),
        ({"pitch_deg": -3.0}, "pitch_deg"),
        ({"height_m": 0.0}, "height_m"),
        ({"fov_deg": 200.0}, "fov_deg"),
        ({"height_m": float("nan")}, "finite"),
        ({"width": 4}, "image size"),
    ],
)
def test_impossible_cameras_are_refused_with_a_reason(kwargs: dict, needle: str) -> None:
    with pytest.raises(CameraError, match=needle):
        SynthCamera(**kwargs)
