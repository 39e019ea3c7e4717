"""A known vehicle that the frame's edge cuts is still measured (PipelineConfig.measure_cut): a car that
stops half out of the picture is reported where it stands and raises its stopped-vehicle alert, and a blob
at the edge that the vehicle's known box cannot explain is not taken for it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from _edge_camera import FPS, H, W, box_corners, edge_calibration, outline_detection

from service.pipeline import CameraPipeline, FrameResult, PipelineConfig
from service.types import Detection

FRAME = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], dtype=np.float32)


@dataclass
class _Car:
    """Along the road at ``speed`` m/s from ``x0``; with ``stop_x``, it brakes at ``decel`` m/s² to stand there."""

    x0: float
    y: float
    speed: float
    stop_x: float | None = None
    decel: float = 4.8

    def x(self, t: float) -> float:
        if self.stop_x is None:
            return self.x0 + self.speed * t
        brake = self.speed**2 / (2 * self.decel)  # (metres to stand still)
        t_brake = (abs(self.stop_x - self.x0) - brake) / abs(self.speed)
        if t <= t_brake:
            return self.x0 + self.speed * t
        tau = min(t - t_brake, abs(self.speed) / self.decel)
        return self.x0 + self.speed * t_brake + self.speed * tau - np.sign(self.speed) * 0.5 * self.decel * tau**2


def _seen(pts: np.ndarray) -> Detection | None:
    """The detection of a silhouette as the camera sees it: its hull cut by the frame (None: out of it)."""
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
    _, inside = cv2.intersectConvexConvex(hull, FRAME)
    return None if inside is None else outline_detection(inside.reshape(-1, 2))


class _Camera:
    def __init__(self, cal, cars: list[_Car], strip: range = range(0)) -> None:
        self.cal, self.cars, self.strip = cal, cars, strip

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        out = []
        for k, car in enumerate(self.cars):
            pts = box_corners(self.cal, car.x(t), car.y)
            if k == 0 and int(round(t * FPS)) in self.strip:
                # A smear from the car's lower corners down to the frame's bottom: a blob that reaches
                # the edge although the car does not.
                low = pts[np.argsort(pts[:, 1])[-2:]]
                pts = np.concatenate([pts, low + [0.0, H]])
            seen = _seen(pts)
            if seen is not None:
                out.append(seen)
        return out


@dataclass
class _Frame:
    result: FrameResult
    how: dict[int, tuple[bool, bool]]  # per track id: (measured, from a cut box) this frame


def _run(cars: list[_Car], config: PipelineConfig, frames: int, strip: range = range(0)) -> list[_Frame]:
    cal = edge_calibration()
    pipe = CameraPipeline(cal, _Camera(cal, cars, strip), config)
    blank = np.zeros((H, W, 3), np.uint8)
    out = []
    for k in range(frames):
        res = pipe.process(blank, k / FPS, k)  # (its records are the pipeline's own, changed by the next frame)
        out.append(_Frame(res, {i: (rec.measured, rec.cut) for i, rec in res.records.items()}))
    return out


def _nearest(frame: _Frame, x: float, y: float):
    """The reported vehicle nearest road point (x, y), or None."""
    vs = frame.result.state.vehicles
    return min(vs, key=lambda v: np.hypot(v.x_m - x, v.y_m - y)) if vs else None


def test_a_car_that_stops_half_out_of_the_picture_is_measured_and_reported_stopped() -> None:
    # Coming towards the camera at 43 km/h, it brakes and stands at 10.5 m, where the frame's bottom
    # cuts off the near third of its image; another car passes in the next lane (the lane is live).
    cal = edge_calibration()
    wreck = _Car(x0=45.0, y=0.0, speed=-12.0, stop_x=10.5)
    assert box_corners(cal, 10.5, 0.0)[:, 1].max() > H + 100  # (cut by more than 100 px)
    passer = _Car(x0=15.0, y=4.0, speed=8.0)
    frames = 250  # 10 s; it stands from 4.1 s on
    results = _run([wreck, passer], PipelineConfig(), frames)
    standing = range(int(5.0 * FPS), frames)
    ids = set()
    for k in standing:
        v = _nearest(results[k], 10.5, 0.0)
        assert v is not None and np.hypot(v.x_m - 10.5, v.y_m) < 0.5, (k, v)
        assert v.speed_kmh < 2.0
        assert results[k].how[v.id] == (True, True)  # measured, from its cut box
        ids.add(v.id)
    assert len(ids) == 1
    (wid,) = ids
    stops = [a for r in results for a in r.result.alerts if a.type == "stopped_vehicle" and a.vehicles == [wid]]
    assert stops and stops[0].t - 4.2 <= 5.0
    assert np.hypot(stops[0].location_m[0] - 10.5, stops[0].location_m[1]) < 0.5

    # Unmeasured, it coasts on at a speed it no longer has until it is dropped: no alert.
    plain = _run([wreck, passer], PipelineConfig(measure_cut=False), frames)
    assert not [a for r in plain for a in r.result.alerts if a.type == "stopped_vehicle"]
    assert all((v := _nearest(plain[k], 10.5, 0.0)) is None or v.speed_kmh > 10.0 for k in standing)


def test_a_car_leaving_by_the_bottom_edge_keeps_an_accurate_course() -> None:
    car = _Car(x0=40.0, y=0.0, speed=-15.0)  # leaves the picture by its bottom edge
    cal = edge_calibration()
    results = _run([car], PipelineConfig(), 60)
    cut = [k for k, r in enumerate(results) if any(c for _, c in r.how.values())]
    assert len(cut) >= 5  # frames with the car cut by the edge
    for k in cut:
        bottom = box_corners(cal, car.x(k / FPS), car.y)[:, 1].max()
        assert bottom > H - 1  # (only when the frame cuts it)
        v = _nearest(results[k], car.x(k / FPS), 0.0)
        # (The outlines are exact: so is the fit of the car's box clipped to the frame.)
        assert v is not None and abs(v.x_m - car.x(k / FPS)) < 0.05
        assert abs(v.speed_kmh - 54.0) < 0.2


def test_a_blob_reaching_the_edge_that_the_car_cannot_explain_is_not_its_fix() -> None:
    # For 10 frames the car's blob runs on to the frame's bottom (a smear), while the car, fully in view,
    # stays far from it: its known box, fitted to the blob's other sides, would not reach the edge.
    car = _Car(x0=40.0, y=0.0, speed=-8.0)
    strip = range(60, 70)
    results = _run([car], PipelineConfig(), 80, strip)
    for k in strip:
        assert list(results[k].how.values()) == [(False, False)]
        v = _nearest(results[k], car.x(k / FPS), 0.0)  # it coasts on its course
        assert v is not None and abs(v.x_m - car.x(k / FPS)) < 0.3
    assert list(results[strip.stop + 1].how.values()) == [(True, False)]
