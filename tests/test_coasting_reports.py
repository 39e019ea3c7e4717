"""What the pipeline reports of vehicles it sees but cannot measure (cut by the frame's edge)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.analyze import analyze_video
from service.calibration_file import load_calibration
from service.detect.base import make_detector
from service.pipeline import PipelineConfig
from service.synth.render import render_scene
from service.synth.scenes import make_scene


@pytest.fixture(scope="module")
def edge_stop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # A breakdown at the near end of the view, on the side of an oncoming lane: the car stops with
    # 40 % of it in the picture, at the left edge, and a faster car passing it takes its blob over.
    scene = tmp_path_factory.mktemp("edge_stop")
    spec = make_scene("stopped", seed=1, duration=14.0, width=960, height=540, event_place=0.04, event_heading="coming")
    render_scene(spec, scene, progress=False)
    return scene


@pytest.fixture(scope="module")
def edge_takeover(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Another such breakdown (seed 13), where the passing car's track takes the stopped car's blob over.
    scene = tmp_path_factory.mktemp("edge_takeover")
    spec = make_scene(
        "stopped", seed=13, duration=14.0, width=960, height=540, event_place=0.04, event_heading="coming"
    )
    render_scene(spec, scene, progress=False)
    return scene


def _ghost_frames(scene: Path, out: Path, config: PipelineConfig) -> list[tuple[int, int, float]]:
    """(frame, id, metres) of reported vehicles more than 10 m from every vehicle in view in the last
    0.5 s (a track that lost its vehicle at the frame's edge is reported for 5 more frames)."""
    cal = load_calibration(scene / "calibration.json")
    analyze_video(scene / "video.mp4", cal, make_detector("motion"), out, config)
    truth = json.loads((scene / "truth.json").read_text())
    at: dict[int, list[tuple[float, float]]] = {}
    for v in truth["vehicles"]:
        for f, x, y in zip(v["frame"], v["x_m"], v["y_m"], strict=True):
            at.setdefault(f, []).append((x, y))
    ghosts = []
    for line in (out / "states.jsonl").read_text().splitlines():
        st = json.loads(line)
        recent = [p for f in range(st["frame"] - 12, st["frame"] + 1) for p in at.get(f, [])]
        true = np.array(recent or [(np.inf, np.inf)])
        for v in st["vehicles"]:
            d = float(np.min(np.hypot(true[:, 0] - v["x_m"], true[:, 1] - v["y_m"])))
            if d > 10.0:
                ghosts.append((st["frame"], v["id"], d))
    return ghosts


def test_a_coasting_vehicle_the_camera_contradicts_is_not_reported(edge_takeover: Path, tmp_path: Path) -> None:
    # Unchecked, the track of the car passing the stopped one takes the stopped car's still blob at the
    # frame's edge, loses it, and coasts on the road at its 105 km/h for almost 4 s, to 111 m behind the
    # camera, while its box stays on the blob.  A coasting box the camera shows empty or elsewhere
    # (`coast_box_margin`) is not reported: without that check alone, the same 95 frames of it come
    # back.  (The stopped car's track coasts only when its cut box is not measured, `measure_cut`.)  On
    # the first breakdown, seed 1, the checks also stopped a far track near the horizon and a young one on
    # a far blob; since the renderer draws exact silhouettes (they were 0.6 px too large all round), that
    # scene makes no ghost at all.
    plain = PipelineConfig(coast_box_margin=None, measure_cut=False)
    unchecked = _ghost_frames(edge_takeover, tmp_path / "unchecked", plain)
    assert len(unchecked) > 50 and max(d for *_, d in unchecked) > 50.0
    assert _ghost_frames(edge_takeover, tmp_path / "checked", PipelineConfig()) == []


def test_a_car_that_breaks_down_at_the_frames_edge_is_reported_stopped(edge_stop: Path, tmp_path: Path) -> None:
    # The same breakdown, 40 % in the picture: its last whole 3D box, fitted to the sides of its cut
    # box that the frame did not make (`measure_cut`), puts it where it stands, and it is reported
    # stopped within 5 s; unmeasured it coasts, unreported, and no one hears of it.
    truth = json.loads((edge_stop / "truth.json").read_text())
    (stop,) = truth["stopped"]
    cal = load_calibration(edge_stop / "calibration.json")

    def stopped_alerts(config: PipelineConfig, out: Path) -> list[dict]:
        analyze_video(edge_stop / "video.mp4", cal, make_detector("motion"), out, config)
        alerts = [json.loads(line) for line in (out / "alerts.jsonl").read_text().splitlines()]
        return [a for a in alerts if a["type"] == "stopped_vehicle"]

    (alert,) = stopped_alerts(PipelineConfig(), tmp_path / "cut")
    assert 0.0 <= alert["t"] - stop["t_stop"] <= 5.0
    assert np.hypot(*(np.asarray(alert["location_m"]) - stop["location_m"])) < 1.0
    # system.json holds the frames where a car was whole in view: this one's end before it stands, cut.
    cars = json.loads((tmp_path / "cut" / "system.json").read_text())["cars"]
    (car,) = [c for c in cars if c["id"] == alert["vehicles"][0]]
    assert car["frames"] and max(car["frames"]) / truth["fps"] < stop["t_stop"]
    assert stopped_alerts(PipelineConfig(measure_cut=False), tmp_path / "plain") == []
