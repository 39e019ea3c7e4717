"""3D boxes from rasterised silhouettes of true boxes, over many random cameras.

The cameras are the synthetic world's explicit pinholes (`service.synth.camera.SynthCamera`,
written independently of `service.geometry`); boxes stand on the road in world metres,
are projected by that camera, filled at 1080p and traced with `cv2.findContours`.
"""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest

from service.box3d import (
    EDGES_U,
    EDGES_V,
    EDGES_W,
    Box3DError,
    box3d_from_contour,
    box_dimensions_m,
    box_road_corners_m,
    boxes3d_from_contours,
    footprint_centre_m,
    footprint_m,
)
from service.calibration import Calibration
from service.geometry import image_to_road, road_to_image
from service.synth.camera import SynthCamera

SIZE = (1920, 1080)
VEHICLES = {"car": (4.5, 1.8, 1.5), "van": (5.5, 2.1, 2.4), "truck": (12.0, 2.55, 4.0)}


def box_world(cx: float, cy: float, length: float, width: float, height: float, heading: float) -> np.ndarray:
    """(8,3) world corners of a box on the road, heading +1 (along +X) or -1."""
    xs = np.array([-length / 2, length / 2]) * heading + cx
    ys = np.array([-width / 2, width / 2]) + cy
    return np.array([[x, y, z] for z in (0.0, height) for y in ys for x in xs])


def silhouette_contour(img_pts: np.ndarray) -> np.ndarray:
    """Rasterise the box's silhouette (filled convex hull) and trace it with findContours."""
    hull = cv2.convexHull(img_pts.astype(np.float32)).reshape(-1, 2)
    x0, y0 = np.floor(hull.min(0)).astype(int) - 3
    x1, y1 = np.ceil(hull.max(0)).astype(int) + 3
    canvas = np.zeros((y1 - y0, x1 - x0), np.uint8)
    shift = 8
    pts = np.round((hull - [x0, y0]) * (1 << shift)).astype(np.int32)
    cv2.fillPoly(canvas, [pts], 255, lineType=cv2.LINE_8, shift=shift)
    contours, _ = cv2.findContours(canvas, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(int(x0), int(y0)))
    return max(contours, key=cv2.contourArea)  # (K, 1, 2) int32, as a detector would pass it


def camera(height: float, pitch: float, yaw: float, roll: float, fov: float) -> SynthCamera:
    return SynthCamera(height_m=height, pitch_deg=pitch, yaw_deg=yaw, roll_deg=roll, fov_deg=fov, width=SIZE[0])


def random_camera(rng: np.random.Generator) -> SynthCamera:
    # Mostly along the road (yaw from 1.2 degrees: vp2 ~50 focal lengths away); one in four
    # looks across it from the roadside (vp1 far outside the image, vehicles beside or
    # behind the camera's foot along the road).  Half look back along the road.
    yaw = rng.uniform(1.2, 60) if rng.random() < 0.75 else rng.uniform(60, 88)
    yaw = yaw * rng.choice([-1, 1]) + rng.choice([0.0, 180.0])
    return camera(rng.uniform(5, 20), rng.uniform(5, 60), yaw, rng.uniform(-10, 10), rng.uniform(30, 90))


def random_vehicle(rng: np.random.Generator, cam: SynthCamera):
    """A random box fully in view, at least 40 px in each image direction, or None."""
    w, h = SIZE
    for _ in range(200):
        kind = str(rng.choice(list(VEHICLES)))
        length, width, height = np.array(VEHICLES[kind]) * rng.uniform(0.9, 1.1, 3)
        ground = cam.image_to_ground(rng.uniform([0, 0], [w, h])[None])[0]
        if not np.all(np.isfinite(ground)) or np.hypot(*ground) > 150 or height > cam.height_m - 0.5:
            continue
        heading = float(rng.choice([-1.0, 1.0]))
        xw = box_world(ground[0], ground[1], length, width, height, heading)
        if np.any(cam.to_camera(xw)[:, 2] < 1.0):
            continue
        img = cam.project(xw)
        if img.min() < 2 or np.any(img.max(0) > [w - 3, h - 3]) or (img.max(0) - img.min(0)).min() < 40:
            continue
        return kind, heading, xw, img
    return None


def truth_in_calibration_frame(cam: SynthCamera, xw: np.ndarray) -> np.ndarray:
    """(8,3) true corners in the calibration's road frame, in the module's corner order:
    0=(x0,y0) 1=(x1,y0) 2=(x1,y1) 3=(x0,y1) on the road, 4-7 above them."""
    road = cam.world_to_road(xw[:4, :2])
    x0, x1 = road[:, 0].min(), road[:, 0].max()
    y0, y1 = road[:, 1].min(), road[:, 1].max()
    z = xw[4, 2]
    xyz = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]] * 2, dtype=float)
    xyz[4:, 2] = z
    return xyz


def metres_per_pixel(cal: Calibration, road_xy: np.ndarray) -> float:
    """The road distance one image pixel spans at a road point (the worse of x and y)."""
    p = road_to_image(cal, road_xy[None])[0]
    r = image_to_road(cal, np.array([p, p + [1.0, 0.0], p + [0.0, 1.0]]))
    return float(max(np.linalg.norm(r[1] - r[0]), np.linalg.norm(r[2] - r[0])))


def edge_vp_sines(corners: np.ndarray, vps: np.ndarray) -> np.ndarray:
    """|sin| of the angle between each of the 12 edges and the direction to its vanishing
    point, measured from the edge's midpoint (homogeneous-safe for far vanishing points)."""
    out = []
    for vp, edges in zip(vps, (EDGES_U, EDGES_V, EDGES_W), strict=True):
        for a, b in edges:
            e = corners[b] - corners[a]
            mid = (corners[a] + corners[b]) / 2
            t = vp[:2] - vp[2] * mid
            out.append(abs(e[0] * t[1] - e[1] * t[0]) / (np.linalg.norm(e) * np.linalg.norm(t)))
    return np.array(out)


def configuration(cal: Calibration, xyz: np.ndarray, img_centre: np.ndarray) -> tuple[str, str, str]:
    """Where the camera stands relative to the box (along and across the road) and where the
    vehicle sits in the image relative to vp1."""

    def region(lo: float, hi: float) -> str:
        return "before" if lo > 0 else "after" if hi < 0 else "within"

    along = region(xyz[0, 0], xyz[1, 0])
    across = region(xyz[0, 1], xyz[2, 1])
    side = "left-of-vp1" if img_centre[0] < cal.vp1[0] else "right-of-vp1"
    return along, across, side


def test_boxes_match_the_truth_over_random_cameras() -> None:
    rng = np.random.default_rng(20260214)
    cases = 0
    along: Counter = Counter()
    across: Counter = Counter()
    sides: Counter = Counter()
    headings: Counter = Counter()
    centre_checked = 0
    far_v = 0
    for _ in range(500):
        cam = random_camera(rng)
        cal = cam.calibration()
        vehicle = random_vehicle(rng, cam)
        if vehicle is None:
            continue
        kind, heading, xw, img = vehicle
        box = box3d_from_contour(silhouette_contour(img), cal, raise_errors=True)
        truth = truth_in_calibration_frame(cam, xw)
        truth_img = road_to_image(cal, truth)
        np.testing.assert_allclose(truth_img[np.argsort(truth_img[:, 0])], img[np.argsort(img[:, 0])], atol=1e-6)

        err = np.linalg.norm(box.corners - truth_img, axis=1)
        assert np.median(err) <= 3.0, (kind, heading, err)
        # Every edge passes through its vanishing point (to rounding).
        assert edge_vp_sines(box.corners, cal.vanishing_points_h()).max() < 1e-7
        # The bottom face is the one on the road, below the top face.
        corners_m = box_road_corners_m(cal, box)
        np.testing.assert_allclose(corners_m[:4, 2], 0.0, atol=1e-12)
        assert np.all(corners_m[4:, 2] > 0.5)
        np.testing.assert_allclose(footprint_m(cal, box), corners_m[:4, :2], atol=1e-6)
        # The footprint centre to 0.15 m, and the dimensions to 0.3 m, wherever a pixel spans
        # at most 0.05 m of road (0.15 m is then 3 pixels, the corner tolerance); farther
        # away a pixel is coarser than the tolerance itself.
        true_centre = truth[:4, :2].mean(axis=0)
        if metres_per_pixel(cal, true_centre) <= 0.05:
            centre_checked += 1
            assert np.linalg.norm(footprint_centre_m(cal, box) - true_centre) <= 0.15, (kind, heading)
            dims = np.array(box_dimensions_m(cal, box))
            true_dims = (truth[1, 0] - truth[0, 0], truth[2, 1] - truth[1, 1], truth[4, 2])
            np.testing.assert_allclose(dims, true_dims, atol=0.3)
        far_v += int(np.linalg.norm(cal.vp2 - cal.pp) > 20 * cal.focal)
        a, c, s = configuration(cal, truth, img.mean(axis=0))
        along[a] += 1
        across[c] += 1
        sides[s] += 1
        headings[heading] += 1
        cases += 1
    assert cases >= 400 and centre_checked >= 200
    assert far_v >= 5, "expected some cameras with vp2 very far away (lines across the road nearly parallel)"
    # Every viewing configuration a road camera meets must have been exercised.
    assert min(along.values()) >= 5 and set(along) == {"before", "after", "within"}, along
    assert min(across.values()) >= 5 and set(across) == {"before", "after", "within"}, across
    assert min(sides.values()) >= 50, sides
    assert min(headings.values()) >= 100 and len(headings) == 2, headings


@pytest.mark.parametrize(
    ("pitch", "yaw", "roll"),
    [
        (20.0, 1.2, 0.0),  # vp2 ~ 50 focal lengths away: lines across the road almost parallel
        (5.0, 10.0, 0.0),  # shallow pitch: w ~ 11 focal lengths below
        (60.0, -40.0, 10.0),  # steep, looking left, rolled
        (30.0, 180.0 + 25.0, -8.0),  # looking back along the road: traffic heads the other way
    ],
)
def test_extreme_cameras_give_exact_boxes_from_exact_outlines(pitch: float, yaw: float, roll: float) -> None:
    """With the exact (non-rasterised) silhouette the box is the truth to rounding."""
    cam = camera(10.0, pitch, yaw, roll, 60.0)
    cal = cam.calibration()
    rng = np.random.default_rng(3)
    done = 0
    for _ in range(40):
        vehicle = random_vehicle(rng, cam)
        if vehicle is None:
            continue
        _, _, xw, img = vehicle
        box = box3d_from_contour(img, cal, raise_errors=True)
        truth = truth_in_calibration_frame(cam, xw)
        np.testing.assert_allclose(box.corners, road_to_image(cal, truth), atol=1e-3)
        np.testing.assert_allclose(box_road_corners_m(cal, box), truth, atol=1e-4)
        assert box.residual_px < 1e-3
        done += 1
    assert done >= 10


def test_batch_equals_single_calls_and_reports_failures() -> None:
    rng = np.random.default_rng(11)
    cam = camera(12.0, 25.0, 30.0, 2.0, 60.0)
    cal = cam.calibration()
    contours = [silhouette_contour(random_vehicle(rng, cam)[3]) for _ in range(6)]
    contours.insert(2, np.array([[1.0, 2.0], [3.0, 4.0]]))
    boxes, reasons = boxes3d_from_contours(contours, cal)
    assert boxes[2] is None and "at least 3" in reasons[2]
    for c, b, r in zip(contours, boxes, reasons, strict=True):
        single = box3d_from_contour(c, cal)
        if b is None:
            assert single is None and r
        else:
            assert r is None
            np.testing.assert_allclose(b.corners, single.corners, atol=1e-9)


@pytest.mark.parametrize(
    ("contour", "message"),
    [
        (np.array([[10.0, 10.0], [20.0, 15.0]]), "at least 3"),
        (np.array([[10.0, 10.0], [20.0, np.nan], [15.0, 30.0]]), "NaN"),
        (np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]]), "one line"),
        (np.zeros((5, 3)), "shape"),
        ("not a contour", "contour"),
    ],
)
def test_bad_contours_get_a_clear_reason(contour, message: str) -> None:
    cal = camera(10.0, 20.0, 25.0, 0.0, 60.0).calibration()
    assert box3d_from_contour(contour, cal) is None
    with pytest.raises(Box3DError, match=message):
        box3d_from_contour(contour, cal, raise_errors=True)


def test_outline_around_a_vanishing_point_is_rejected() -> None:
    """Looking steeply down, w is in the image; an outline around it has no w tangents."""
    cam = camera(10.0, 80.0, 30.0, 0.0, 90.0)
    cal = cam.calibration()
    w = cal.vanishing_points_h()[2]
    c = w[:2] / w[2]
    ring = c + 50 * np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 40)), np.sin(np.linspace(0, 2 * np.pi, 40))])
    with pytest.raises(Box3DError, match="vanishing point"):
        box3d_from_contour(ring, cal, raise_errors=True)


def test_a_car_with_a_cabin_is_boxed_by_its_body() -> None:
    """Real vehicles are not boxes: a body with a shorter, narrower cabin on top.  The box's
    footprint follows the body (bottom tangents weigh more than top ones), and the fit's
    residual tells such shapes from true boxes."""
    rng = np.random.default_rng(77)
    centre_err, res_cabin, res_box = [], [], []
    while len(centre_err) < 80:
        cam = random_camera(rng)
        cal = cam.calibration()
        vehicle = random_vehicle(rng, cam)
        if vehicle is None:
            continue
        _, _, xw, img = vehicle
        truth = truth_in_calibration_frame(cam, xw)
        if metres_per_pixel(cal, truth[:4, :2].mean(axis=0)) > 0.05:
            continue
        length, width, height = abs(xw[1, 0] - xw[0, 0]), xw[2, 1] - xw[0, 1], xw[4, 2]
        cx, cy = xw[:4, :2].mean(axis=0)
        body = box_world(cx, cy, length, width, 0.55 * height, 1.0)
        cabin = box_world(cx, cy, 0.5 * length, width - 0.2, height, 1.0)
        car = box3d_from_contour(silhouette_contour(cam.project(np.vstack([body, cabin]))), cal, raise_errors=True)
        box = box3d_from_contour(silhouette_contour(img), cal, raise_errors=True)
        centre_err.append(np.linalg.norm(footprint_centre_m(cal, car) - truth[:4, :2].mean(axis=0)))
        res_cabin.append(car.residual_px)
        res_box.append(box.residual_px)
    assert np.median(centre_err) <= 0.15
    assert np.mean(np.array(centre_err) <= 0.3) >= 0.75
    assert np.median(res_cabin) > 10 * np.median(res_box)


def test_vanishing_point_ten_million_pixels_away() -> None:
    """A camera looking straight along the road: lines across it are parallel in the image
    to 1e-5 px over the frame (vp2 at 10^7 px).  Boxes come out exact from exact outlines,
    and within the usual tolerance from rasterised ones, on both sides of the road."""
    cal = Calibration([959.8, -200.0], [1.0e7, -200.0], [960.0, 540.0], 0.05)
    rng = np.random.default_rng(8)
    done = 0
    for cy in (-8.0, -3.5, 0.0, 3.5, 8.0):
        for _ in range(4):
            x0, y0 = rng.uniform(15, 45), cy + rng.uniform(-1, 1)
            length, width, height = VEHICLES[str(rng.choice(list(VEHICLES)))]
            bounds = np.array([x0, x0 + length, y0, y0 + width, 0.0, height])
            truth = bounds.reshape(3, 2)[np.arange(3), np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]] * 2)]
            truth[4:, 2] = height
            img = road_to_image(cal, truth)
            if img.min() < 2 or np.any(img.max(axis=0) > [SIZE[0] - 3, SIZE[1] - 3]):
                continue
            exact = box3d_from_contour(img, cal, raise_errors=True)
            np.testing.assert_allclose(exact.corners, img, atol=1e-3)
            box = box3d_from_contour(silhouette_contour(img), cal, raise_errors=True)
            assert np.median(np.linalg.norm(box.corners - img, axis=1)) <= 3.0
            assert edge_vp_sines(box.corners, cal.vanishing_points_h()).max() < 1e-7
            if metres_per_pixel(cal, truth[:4, :2].mean(axis=0)) <= 0.05:
                assert np.linalg.norm(footprint_centre_m(cal, box) - truth[:4, :2].mean(axis=0)) <= 0.15
            done += 1
    assert done >= 12
