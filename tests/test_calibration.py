"""Calibration: vanishing points, focal length, scale, both file forms, and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from service.calibration import Calibration, CalibrationError, calibrate_from_lines, vanishing_point
from service.calibration_file import calibration_from_dict, load_calibration, save_calibration
from service.geometry import image_to_road, road_distance, road_to_image

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _segments_through(vp: np.ndarray, starts: np.ndarray, length: float) -> np.ndarray:
    d = vp[None, :] - starts
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.hstack([starts, starts + length * d])


def test_vanishing_point_is_exact_for_exact_lines() -> None:
    vp = np.array([812.5, -2400.0])
    starts = np.array([[100.0, 1000.0], [900.0, 1050.0], [1700.0, 990.0], [400.0, 700.0]])
    got = vanishing_point(_segments_through(vp, starts, 300.0))
    np.testing.assert_allclose(got[:2] / got[2], vp, rtol=1e-9)


def test_vanishing_point_far_away_stays_homogeneous() -> None:
    # Nearly parallel image lines: the vanishing point is 1e9 px away but still finite.
    vp = np.array([1e9, 400.0])
    starts = np.array([[100.0, 300.0], [120.0, 700.0], [90.0, 900.0]])
    got = vanishing_point(_segments_through(vp, starts, 500.0))
    assert abs(got[2]) < 1e-6
    np.testing.assert_allclose(got[1] / got[0], vp[1] / vp[0], atol=1e-9)


def test_focal_and_orthogonal_basis() -> None:
    cal = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.5, 540.5], 0.0182)
    expected = math.sqrt(
        -np.dot(np.subtract([144.737, 34.7794], [960.5, 540.5]), np.subtract([12183.58, 615.45], [960.5, 540.5]))
    )
    assert cal.focal == pytest.approx(expected)
    assert abs(np.dot(cal.e_u, cal.e_v)) < 1e-12
    assert abs(np.dot(cal.normal, cal.e_u)) < 1e-12
    # The road normal's image is the third vanishing point: it lies on the ray of `normal`.
    w = cal.vp3[:2] / cal.vp3[2]
    ray = np.array([w[0] - 960.5, w[1] - 540.5, cal.focal])
    np.testing.assert_allclose(ray / np.linalg.norm(ray), cal.normal * np.sign(cal.normal[2]), atol=1e-9)


def test_brno_convention_distance() -> None:
    # Brno's loading.py: X = C + t g with t = -(n·C + 10)/(n·g); distances = scale * |X1 - X2|.
    vp1, vp2, pp, scale = np.array([144.737, 34.7794]), np.array([12183.58, 615.45]), np.array([960.5, 540.5]), 0.0182
    f = math.sqrt(-np.dot(vp1 - pp, vp2 - pp))
    w = np.cross(np.r_[vp1 - pp, f], np.r_[vp2 - pp, f])
    n3 = np.r_[w[:2] / w[2] * f, f]
    n = n3 / np.linalg.norm(n3)
    C = np.r_[pp, 0.0]

    def brno(p: np.ndarray) -> np.ndarray:
        g = np.r_[p, f] - C
        t = -(n @ C + 10) / (n @ g)
        return C + t * g

    p1, p2 = np.array([700.0, 900.0]), np.array([800.0, 600.0])
    expected = scale * np.linalg.norm(brno(p1) - brno(p2))
    cal = Calibration(vp1, vp2, pp, scale)
    assert road_distance(cal, np.r_[p1, p2])[0] == pytest.approx(expected, rel=1e-12)


def test_road_frame_axes() -> None:
    cal = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.5, 540.5], 0.0182)
    xy = image_to_road(cal, np.array([[960.0, 900.0]]))[0]
    ahead = road_to_image(cal, np.array([[xy[0] + 5.0, xy[1]]]))[0]
    # Moving +x along the road heads towards vp1 in the image.
    v_img = ahead - np.array([960.0, 900.0])
    to_vp1 = np.array([144.737, 34.7794]) - np.array([960.0, 900.0])
    assert np.dot(v_img, to_vp1) > 0
    up = road_to_image(cal, np.array([[xy[0], xy[1], 1.5]]))[0]
    assert up[1] < 900.0  # a point 1.5 m above the road is higher in the image
    assert cal.camera_height_m > 0


def test_above_horizon_is_nan() -> None:
    cal = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.5, 540.5], 0.0182)
    out = image_to_road(cal, np.array([[960.0, -500.0], [960.0, 900.0]]))
    assert np.all(np.isnan(out[0])) and np.all(np.isfinite(out[1]))


def test_scale_from_reference_reproduces_length() -> None:
    cal = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.5, 540.5])
    segs_u = np.array([[500.0, 1000, 300, 500], [1200, 1000, 700, 500]])
    starts = np.array([[500.0, 1000], [300, 500]])
    segs_v = _segments_through(cal.vp2, starts, 400.0)
    got = calibrate_from_lines(
        np.vstack([_segments_through(cal.vp1, np.array([[500.0, 1000], [1200, 1000], [900, 900]]), 300.0)]),
        segs_v,
        cal.pp,
        reference=(np.array([[600.0, 900.0], [650.0, 600.0]]), 12.5),
    )
    assert segs_u.shape == (2, 4)
    d = road_distance(got, np.array([600.0, 900.0, 650.0, 600.0]))[0]
    assert d == pytest.approx(12.5, rel=1e-9)
    np.testing.assert_allclose(got.vp1, cal.vp1, rtol=1e-9)
    np.testing.assert_allclose(got.vp2, cal.vp2, rtol=1e-7)


@pytest.mark.skipif(not (DATA / "calibrations").exists(), reason="../shared/data/calibrations is absent")
def test_kraten_lines_agree_with_its_calibration() -> None:
    lines = json.loads((DATA / "calibrations" / "kraten_cars.lines.json").read_text())
    ref = json.loads((DATA / "calibrations" / "kraten_cars.calibration.json").read_text())
    cal = calibration_from_dict(lines)
    # The published file weights lines slightly differently; focal within 3 %, vp1 within 5 px.
    assert cal.focal == pytest.approx(ref["focal"], rel=0.03)
    assert np.linalg.norm(cal.vp1 - np.array(ref["vp1"])) < 5.0
    pts = lines["reference"]["points"]
    assert road_distance(cal, np.r_[pts[0], pts[1]])[0] == pytest.approx(lines["reference"]["distance_m"], rel=1e-9)
    published = load_calibration(DATA / "calibrations" / "kraten_cars.calibration.json")
    assert published.camera_height_m == pytest.approx(9.2, abs=0.1)  # as its README states


def _lines_doc() -> dict:
    cal = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.5, 540.5])
    lu = _segments_through(cal.vp1, np.array([[500.0, 1000], [1200, 1000], [900, 900]]), 300.0)
    lv = _segments_through(cal.vp2, np.array([[500.0, 1000], [300, 500]]), 400.0)
    return {
        "lines_u": lu.tolist(),
        "lines_v": lv.tolist(),
        "reference": {"points": [[600.0, 900.0], [650.0, 600.0]], "distance_m": 12.5},
        "image_size": [1920, 1080],
    }


BAD_INPUTS = [
    ("one segment in lines_u", lambda d: d.update(lines_u=d["lines_u"][:1]), "at least 2"),
    ("NaN in a segment", lambda d: d["lines_v"][0].__setitem__(0, float("nan")), "finite"),
    ("zero-length segment", lambda d: d["lines_u"].__setitem__(0, [5.0, 5.0, 5.0, 5.0]), "zero length"),
    (
        "all segments parallel",
        lambda d: d.update(
            lines_u=[[0, 0, 100, 100], [0, 50, 100, 150]], lines_v=[[0, 200, 100, 300], [0, 400, 100, 500]]
        ),
        "same point",
    ),
    ("zero-length reference", lambda d: d["reference"].update(points=[[600.0, 900.0], [600.0, 900.0]]), "zero length"),
    ("negative reference distance", lambda d: d["reference"].update(distance_m=-3.0), "greater than 0"),
    (
        "reference above the horizon",
        lambda d: d["reference"].update(points=[[600.0, -900.0], [650.0, 600.0]]),
        "horizon",
    ),
    ("no reference and no scale", lambda d: d.pop("reference"), "reference"),
    ("no principal point", lambda d: d.pop("image_size"), "principal point"),
    ("segments not lists", lambda d: d.update(lines_u="abc"), "lines_u"),
]


@pytest.mark.parametrize(("name", "mutate", "needle"), BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_line_groups_are_rejected_clearly(name: str, mutate, needle: str) -> None:
    doc = _lines_doc()
    calibration_from_dict(doc)  # the unmodified document is fine
    mutate(doc)
    with pytest.raises(CalibrationError) as err:
        calibration_from_dict(doc)
    assert needle in str(err.value), str(err.value)


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        ({"vp1": [100.0, 100.0], "vp2": [200.0, 100.0], "pp": [960.0, 540.0]}, ">= 0"),
        ({"vp1": [100.0, 100.0], "vp2": [100.0, 100.0], "pp": [960.0, 540.0]}, "same point"),
        ({"vp1": [100.0, float("nan")], "vp2": [9000.0, 600.0], "pp": [960.0, 540.0]}, "finite"),
        ({"vp1": [100.0, 30.0], "vp2": [9000.0, 600.0], "pp": [960.0, 540.0], "scale": 0}, "greater than 0"),
        ({"vp1": [100.0, 30.0], "vp2": [9000.0, 600.0]}, "principal point"),
        ({"vp1": "x", "vp2": [9000.0, 600.0], "pp": [960.0, 540.0]}, "vp1"),
        ({"vp": [1, 2]}, "unrecognised"),
        ([1, 2, 3], "JSON object"),
    ],
)
def test_bad_vanishing_point_calibrations(doc: object, needle: str) -> None:
    with pytest.raises(CalibrationError) as err:
        calibration_from_dict(doc)
    assert needle in str(err.value), str(err.value)


def test_a_calibration_for_other_frames_is_refused_where_the_frames_are_known() -> None:
    """Calibrated on 1080p, measuring a 480x270 stream: every metre would be wrong, so it is refused."""
    lines = _lines_doc()  # declares 1920x1080
    vp = {"vp1": [144.737, 34.7794], "vp2": [12183.58, 615.45], "pp": [960.5, 540.5], "scale": 0.02}
    for doc in (lines, vp):
        calibration_from_dict(doc)  # the frames unknown: nothing to check against
        calibration_from_dict(doc, (1920, 1080))
    with pytest.raises(CalibrationError, match="is for 1920x1080 images but the frames are 480x270"):
        calibration_from_dict(lines, (480, 270))
    with pytest.raises(CalibrationError, match=r"principal point \(960.5, 540.5\) lies outside the 480x270 frame"):
        calibration_from_dict(vp, (480, 270))
    with pytest.raises(CalibrationError, match="is for 1920x1080 images"):
        calibration_from_dict({**vp, "image_size": [1920, 1080]}, (1280, 720))  # pp inside, size declared
    # without pp, the principal point is the declared image's centre, then the frames' own
    assert calibration_from_dict({**vp, "pp": None, "image_size": [1920, 1080]}, (1920, 1080)).pp.tolist() == [
        960.0,
        540.0,
    ]
    assert calibration_from_dict({**vp, "pp": None}, (480, 270)).pp.tolist() == [240.0, 135.0]


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    cal = calibration_from_dict(_lines_doc())
    path = tmp_path / "cal.json"
    save_calibration(cal, path)
    back = load_calibration(path)
    np.testing.assert_allclose(back.vp1, cal.vp1)
    np.testing.assert_allclose(back.vp2, cal.vp2)
    assert back.scale == pytest.approx(cal.scale)
    assert json.loads(path.read_text())["focal"] == pytest.approx(cal.focal)


def test_load_reports_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(bad)
