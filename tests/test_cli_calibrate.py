"""`crashcast calibrate` and `crashcast measure` as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.calibration import Calibration
from service.geometry import road_to_image


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "crashcast", *args], capture_output=True, text=True, timeout=60)


def _write_lines(tmp: Path) -> tuple[Path, Calibration]:
    truth = Calibration([144.737, 34.7794], [12183.58, 615.45], [960.0, 540.0], 0.0182)

    def through(vp: np.ndarray, starts: list[list[float]]) -> list[list[float]]:
        s = np.array(starts)
        d = vp - s
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.hstack([s, s + 250 * d]).tolist()

    ref_pts = road_to_image(truth, np.array([[40.0, 1.0], [52.0, 1.0]]))
    doc = {
        "lines_u": through(truth.vp1, [[500, 1000], [1200, 1000], [900, 900]]),
        "lines_v": through(truth.vp2, [[500, 1000], [300, 500]]),
        "reference": {"points": ref_pts.tolist(), "distance_m": 12.0},
        "image_size": [1920, 1080],
    }
    path = tmp / "lines.json"
    path.write_text(json.dumps(doc))
    return path, truth


def test_calibrate_then_measure(tmp_path: Path) -> None:
    lines, truth = _write_lines(tmp_path)
    res = _run("calibrate", str(lines))
    assert res.returncode == 0, res.stderr
    cal = json.loads(res.stdout)
    assert set(cal) >= {"vp1", "vp2", "pp", "scale", "focal"}
    assert cal["focal"] == pytest.approx(truth.focal, rel=1e-6)
    assert cal["scale"] == pytest.approx(truth.scale, rel=1e-6)
    cal_path = tmp_path / "cal.json"
    cal_path.write_text(res.stdout)
    pts = road_to_image(truth, np.array([[30.0, 0.0], [45.0, 0.0], [30.0, 3.5]]))
    pairs = {"pairs": [[*pts[0], *pts[1]], [*pts[0], *pts[2]]]}
    (tmp_path / "pairs.json").write_text(json.dumps(pairs))
    res = _run("measure", str(cal_path), str(tmp_path / "pairs.json"))
    assert res.returncode == 0, res.stderr
    np.testing.assert_allclose(json.loads(res.stdout), [15.0, 3.5], rtol=1e-6)


def test_calibrate_rejects_impossible_input_with_reason(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"lines_u": [[0, 0, 1, 1]], "lines_v": [[0, 0, 1, 0], [0, 5, 1, 5]], "scale": 1}))
    res = _run("calibrate", str(bad))
    assert res.returncode == 2
    assert "at least 2" in res.stderr


def test_measure_rejects_bad_pairs(tmp_path: Path) -> None:
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"vp1": [144.7, 34.8], "vp2": [12183.6, 615.5], "pp": [960, 540], "scale": 0.018}))
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps({"pairs": [[1, 2, 3]]}))
    res = _run("measure", str(cal), str(pairs))
    assert res.returncode == 2
    assert "x1, y1, x2, y2" in res.stderr
