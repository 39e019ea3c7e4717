"""A vehicle whose blob merges with another's keeps its course while the blob still holds it
(PipelineConfig.merged_hold_s); a wreck that stops inside a merged blob is measured again at once."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from _edge_camera import FPS, box_corners, edge_calibration, outline_detection, run_states

from service.pipeline import PipelineConfig
from service.types import Detection

FRAMES = 125  # 5 s
MERGE = range(40, 90)  # 2 s in one blob with a car that is never seen alone


@dataclass
class _Car:
    x0: float  # road position at t = 0, m
    y: float
    speed: float  # m/s along the road
    stop_t: float | None = None  # it stops dead here (a crash)
    length: float = 4.5
    width: float = 1.8

    def x(self, t: float) -> float:
        return self.x0 + self.speed * (t if self.stop_t is None else min(t, self.stop_t))

    def corners(self, cal, t: float) -> np.ndarray:
        return box_corners(cal, self.x(t), self.y, self.length, self.width)


class _Camera:
    """Detector at the camera's edge: the car's box outline, merged in `MERGE` with its tailgater's."""

    def __init__(self, cal, car: _Car, tailgater: _Car, merge: range) -> None:
        self.cal, self.car, self.tailgater, self.merge = cal, car, tailgater, merge

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        pts = self.car.corners(self.cal, t)
        if int(round(t * FPS)) in self.merge:
            pts = np.concatenate([pts, self.tailgater.corners(self.cal, t)])
        return [outline_detection(pts)]


def _run(car: _Car, tailgater: _Car, config: PipelineConfig, merge: range = MERGE) -> list[tuple[float, float, float]]:
    """Per frame (one vehicle is reported throughout): (x_m, speed km/h, footprint length m)."""
    cal = edge_calibration()
    out = []
    for k, st in enumerate(run_states(cal, _Camera(cal, car, tailgater, merge), config, FRAMES)):
        if k >= 10:  # (reported from its third fix on)
            (v,) = st.vehicles
            out.append((v.x_m, v.speed_kmh, float(np.ptp(np.asarray(v.footprint_m)[:, 0]))))
    return out


def _errors(states: list[tuple[float, float, float]], car: _Car, frames: range) -> tuple[float, float]:
    """Worst position (m) and speed (km/h) error over `frames`."""
    pos = max(abs(states[k - 10][0] - car.x(k / FPS)) for k in frames)
    spd = max(abs(states[k - 10][1] - abs(car.speed) * 3.6) for k in frames)
    return pos, spd


def test_a_vehicle_merged_with_its_tailgater_keeps_its_course() -> None:
    car, tailgater = _Car(x0=15.0, y=0.0, speed=20.0), _Car(x0=9.5, y=0.0, speed=20.0)
    held = _run(car, tailgater, PipelineConfig())
    plain = _run(car, tailgater, PipelineConfig(merged_hold_s=0.0))
    during = range(MERGE.start, MERGE.stop + 10)  # and the first frames after it
    # Without the hold, the merged blob's centre (2.75 m behind the car's) becomes a fix after four
    # refusals, and the course is dragged back and forth; with it the car coasts through on its course.
    pos_plain, spd_plain = _errors(plain, car, during)
    pos_held, spd_held = _errors(held, car, during)
    assert pos_plain > 1.0 and spd_plain > 5.0
    assert pos_held < 0.3 and spd_held < 1.0
    assert max(s[2] for s in held) < 5.0  # the merged size was never taken for the car's


def test_a_wreck_stopped_in_a_merged_blob_is_measured_at_once() -> None:
    # Both cars stop dead in one blob: the course runs on out of the blob, so the hold lets go after the
    # usual four refusals and the wreck is measured exactly as without the hold, and reported standing.
    car = _Car(x0=15.0, y=0.0, speed=20.0, stop_t=MERGE.start / FPS)
    tailgater = _Car(x0=9.0, y=0.0, speed=20.0, stop_t=MERGE.start / FPS)
    merge = range(MERGE.start, FRAMES)
    held = _run(car, tailgater, PipelineConfig(), merge)
    assert held == _run(car, tailgater, PipelineConfig(merged_hold_s=0.0), merge)
    assert all(s[1] < 5.0 for s in held[MERGE.start + int(1.6 * FPS) - 10 :])


def test_the_hold_lasts_merged_hold_s_and_no_longer() -> None:
    # Merged for 3.6 s: after the 2 s hold the blob is measured again (its size learnt anew), rather than
    # the car coasting on for ever.
    car, tailgater = _Car(x0=10.0, y=0.0, speed=15.0), _Car(x0=4.5, y=0.0, speed=15.0)
    merge = range(30, FRAMES)
    states = _run(car, tailgater, PipelineConfig(merged_hold_s=2.0), merge)
    length = [s[2] for s in states]
    held_until = merge.start + int(2.0 * FPS)
    assert max(length[: held_until - 10]) < 5.0
    assert min(length[held_until - 10 + 3 :]) > 8.0


def test_a_blob_longer_than_any_vehicle_is_not_reported_as_one() -> None:
    # A car and a second one 25 m behind it in one blob (a queue seen from afar) make a 30 m footprint:
    # no road vehicle is that long (PipelineConfig.max_vehicle_length_m), so nothing is reported for it,
    # until the blob is the car alone again; with the limit lifted the 30 m "vehicle" is reported.
    car, queue = _Car(x0=45.0, y=0.0, speed=20.0), _Car(x0=20.0, y=0.0, speed=20.0)
    cal = edge_calibration()

    def lengths(config: PipelineConfig) -> list[list[float]]:
        return [
            [float(np.ptp(np.asarray(v.footprint_m)[:, 0])) for v in st.vehicles]
            for st in run_states(cal, _Camera(cal, car, queue, range(0, 40)), config, 80)
        ]

    lifted = lengths(PipelineConfig(max_vehicle_length_m=1e9))
    assert all(len(ls) == 1 and ls[0] > 25.25 for ls in lifted[10:40])
    states = lengths(PipelineConfig())
    assert all(ls == [] for ls in states[:40])
    assert all(len(ls) == 1 and ls[0] < 5.0 for ls in states[50:])
