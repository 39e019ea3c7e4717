"""Image <-> road projection against the synthetic world's independent pinhole camera."""

from __future__ import annotations

import numpy as np
import pytest

from service.calibration import Calibration
from service.geometry import horizon_line, image_to_road, road_distance, road_to_image
from service.synth.camera import SynthCamera

W, H = 1920, 1080


def random_cameras(seed: int, n: int) -> list[SynthCamera]:
    rng = np.random.default_rng(seed)
    cams = []
    for _ in range(n):
        yaw = rng.uniform(1.2, 88) * rng.choice([-1, 1]) + rng.choice([0.0, 180.0])
        cams.append(
            SynthCamera(
                height_m=rng.uniform(5, 20),
                pitch_deg=rng.uniform(5, 60),
                yaw_deg=yaw,
                roll_deg=rng.uniform(-10, 10),
                fov_deg=rng.uniform(30, 90),
                width=W,
                height=H,
            )
        )
    return cams


def below_horizon(cam: SynthCamera, rng: np.random.Generator, n: int) -> np.ndarray:
    """Pixels of the image (and a margin beyond it) whose rays meet the road within 300 m."""
    uv = rng.uniform([-200, -200], [W + 200, H + 200], (4 * n, 2))
    ground = cam.image_to_ground(uv)
    keep = np.all(np.isfinite(ground), axis=1) & (np.hypot(*ground.T) < 300)
    return uv[keep][:n]


@pytest.mark.parametrize("cam", random_cameras(1, 40), ids=lambda c: f"yaw{c.yaw_deg:.0f}-pitch{c.pitch_deg:.0f}")
def test_projection_matches_the_camera_and_round_trips(cam: SynthCamera) -> None:
    cal = cam.calibration()
    rng = np.random.default_rng(int(abs(cam.yaw_deg) * 1000))
    uv = below_horizon(cam, rng, 2000)
    assert len(uv) > 500
    road = image_to_road(cal, uv)
    # Against the camera's own ray casting, in crashcast's road frame.
    np.testing.assert_allclose(road, cam.world_to_road(cam.image_to_ground(uv)), rtol=1e-9, atol=1e-9)
    # image -> road -> image.
    np.testing.assert_allclose(road_to_image(cal, road), uv, atol=1e-6)
    # road -> image -> road, on the road and at heights (vehicle roofs) against the camera.
    xy = cam.world_to_road(rng.uniform([-60, -60], [60, 60], (2000, 2)))
    img = road_to_image(cal, xy)
    seen = np.all(np.isfinite(img), axis=1)
    assert seen.sum() > 100
    np.testing.assert_allclose(image_to_road(cal, img[seen]), xy[seen], rtol=1e-9, atol=1e-8)
    z = rng.uniform(0, 4.0, len(xy))
    xyz = np.column_stack([xy, z])
    world = np.column_stack([cam.road_to_world(xy), z])
    expected = cam.project(world)
    got = road_to_image(cal, xyz)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(expected))
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # Road distances are world distances.
    pairs = np.hstack([uv[:500], uv[500:1000]])
    gw = cam.image_to_ground(uv[:1000])
    np.testing.assert_allclose(road_distance(cal, pairs), np.hypot(*(gw[:500] - gw[500:1000]).T), rtol=1e-9)


@pytest.mark.parametrize("cam", random_cameras(2, 15), ids=lambda c: f"yaw{c.yaw_deg:.0f}-pitch{c.pitch_deg:.0f}")
def test_above_the_horizon_is_nan(cam: SynthCamera) -> None:
    cal = cam.calibration()
    rng = np.random.default_rng(5)
    # Out to three focal lengths from the centre: both sides of the horizon, for any pitch >= 5 deg.
    uv = np.array(cam.pp) + cam.focal * rng.uniform(-3, 3, (5000, 2))
    rays_up = cam.pixel_rays(uv)[:, 2] >= 0  # never reach the road
    line = horizon_line(cal)
    side = uv @ line[:2] + line[2]
    road = image_to_road(cal, uv)
    assert rays_up.sum() > 100 and (~rays_up).sum() > 100
    assert np.all(np.isnan(road[rays_up]))
    far = np.abs(side) > 1e-6 * np.abs(line[2]).max()  # clear of the horizon line itself
    assert np.all(np.isfinite(road[~rays_up & far]))
    # The horizon separates them: one sign of the line's equation is the sky.
    sky = np.sign(side[rays_up & far])
    assert np.all(sky == sky[0]) and np.all(np.sign(side[~rays_up & far]) == -sky[0])
    # Road points behind the camera have no image; all others have one.
    xy = rng.uniform(-200, 200, (2000, 2))
    behind = cam.to_camera(np.column_stack([xy, np.zeros(len(xy))]))[:, 2] <= 0
    img = road_to_image(cal, cam.world_to_road(xy))
    assert behind.sum() > 100
    np.testing.assert_array_equal(np.isnan(img).any(axis=1), behind)


def test_vectorised_calls_equal_per_point_calls() -> None:
    cam = random_cameras(3, 1)[0]
    cal = cam.calibration()
    rng = np.random.default_rng(9)
    uv = np.array(cam.pp) + cam.focal * rng.uniform(-3, 3, (300, 2))  # some above the horizon: NaN rows
    road = image_to_road(cal, uv)
    one = np.array([image_to_road(cal, p)[0] for p in uv])
    np.testing.assert_array_equal(road, one)
    assert np.isnan(road).any() and np.isfinite(road).any()
    xyz = np.column_stack([rng.uniform(-80, 80, (300, 2)), rng.uniform(0, 4, 300)])
    for arr in (xyz[:, :2], xyz):
        img = road_to_image(cal, arr)
        np.testing.assert_array_equal(img, np.array([road_to_image(cal, p) for p in arr]))
        np.testing.assert_array_equal(img.reshape(3, 100, 2), road_to_image(cal, arr.reshape(3, 100, -1)))
    assert road_to_image(cal, xyz[0]).shape == (2,)


def test_far_vanishing_points_project_without_loss() -> None:
    """vp2 10^7 px away (cross lines practically parallel): still exact to rounding."""
    cal = Calibration([959.8, -200.0], [1.0e7, -200.0], [960.0, 540.0], 0.05)  # f ~ 1200 px
    uv = np.column_stack([np.linspace(0, W, 50), np.linspace(300, H, 50)])
    np.testing.assert_allclose(road_to_image(cal, image_to_road(cal, uv)), uv, atol=1e-6)


def test_bad_road_points_are_refused() -> None:
    cal = random_cameras(4, 1)[0].calibration()
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        road_to_image(cal, np.zeros((5, 1)))
