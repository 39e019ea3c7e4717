"""A track that starts where a vehicle the tracker lost was due continues that vehicle (PipelineConfig.relink_*)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from _edge_camera import FPS, box_corners, edge_calibration, outline_detection, run_states

from service.pipeline import PipelineConfig
from service.tracking import Tracker
from service.types import Detection

SECONDS = 3.5
# 0.8 s unseen (a passing truck hides it): at 30 m/s the image tracker's coasting box has lost it by then.
GAP = set(range(20, 40))


@dataclass
class _Car:
    x0: float  # road position at t = 0, m
    y: float
    speed: float  # m/s along the road
    length: float = 4.5
    width: float = 1.8
    frames: set[int] | None = None  # frames it is seen in (None: all)


class _Camera:
    """Detector at the camera's edge: each car's box outline, in the frames it is seen in."""

    def __init__(self, cal, cars: list[_Car]) -> None:
        self.cal, self.cars = cal, cars

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        k = int(round(t * FPS))
        return [
            outline_detection(box_corners(self.cal, c.x0 + c.speed * t, c.y, c.length, c.width))
            for c in self.cars
            if c.frames is None or k in c.frames
        ]


def _run(cars: list[_Car], config: PipelineConfig) -> list[dict[int, tuple[float, float]]]:
    """Per frame: reported vehicle id -> (x_m, speed km/h)."""
    cal = edge_calibration()
    return [
        {v.id: (v.x_m, v.speed_kmh) for v in st.vehicles}
        for st in run_states(cal, _Camera(cal, cars), config, int(SECONDS * FPS))
    ]


def _ids(states: list[dict]) -> set[int]:
    return {i for s in states for i in s}


def _hidden_car() -> _Car:
    return _Car(x0=30.0, y=0.0, speed=30.0, frames=set(range(int(SECONDS * FPS))) - GAP)


def test_a_vehicle_lost_by_the_image_tracker_keeps_its_id_and_course() -> None:
    # Without relinking the car comes back from behind the truck as a second vehicle ...
    assert len(_ids(_run([_hidden_car()], PipelineConfig(relink_gap_s=0.0)))) == 2
    states = _run([_hidden_car()], PipelineConfig())
    # ... with it, one vehicle throughout, reported again from its first fix after the gap, its speed right
    # at once (the course it had, not a young track's first guesses).
    assert len(_ids(states)) == 1
    (car,) = _ids(states)
    back = max(GAP) + 1
    first = next(k for k in range(back, len(states)) if car in states[k])
    assert first <= back + 3  # (the new image track's confirmation hits)
    # (Until 120 m: beyond, its fixes say too little to be used, and its course soon coasts out of range.)
    near = int((120.0 - 30.0) / 30.0 * FPS)
    assert max(abs(s[car][1] - 108.0) for s in states[first:near]) < 2.0


def test_a_vehicle_elsewhere_or_of_another_size_is_not_the_lost_one() -> None:
    # A car entering in the other direction during the gap, and a truck turning up where the lost car is
    # due (its size is not the car's), are new vehicles; the lost car's id is no one's after the gap.
    newcomer = _Car(x0=90.0, y=-3.5, speed=-25.0, frames=set(range(30, int(SECONDS * FPS))))
    hidden = _Car(x0=30.0, y=0.0, speed=30.0, frames=set(range(20)))
    truck = _Car(x0=30.0, y=0.0, speed=30.0, length=12.0, width=2.5, frames=set(range(40, int(SECONDS * FPS))))
    states = _run([hidden, newcomer, truck], PipelineConfig())
    before = _ids(states[:20])
    assert len(before) == 1
    (lost,) = before
    after = _ids(states[45:])
    assert len(after) == 2 and lost not in after


def test_tracker_adopt_ends_the_lost_track_and_hands_on_its_id() -> None:
    tr = Tracker()
    a = [Detection(box=np.array([100.0, 100.0, 160.0, 140.0]), score=0.9, cls="car")]
    b = [Detection(box=np.array([400.0, 300.0, 480.0, 350.0]), score=0.9, cls="truck")]
    for k in range(5):
        out = tr.update(a, k / FPS)
    (old,) = out  # confirmed by now
    for k in range(5, 9):  # a unseen: it coasts; b starts a track
        out = tr.update(b, k / FPS)
    (new,) = [t for t in out if t.id != old.id]
    with pytest.raises(ValueError, match="not lost"):
        tr.adopt(old.id, new.id)  # (new was matched this frame)
    tr.adopt(new.id, old.id)
    assert [t.id for t in tr.live_tracks()] == [old.id]
    (again,) = tr.update(b, 9 / FPS)
    assert again.id == old.id and again.hits == old.hits + new.hits + 1
    assert tr.removed_ids == []
    with pytest.raises(KeyError, match="no live track"):
        tr.adopt(new.id, old.id)


class _DuplicateCamera:
    """A car standing at 30 m; from frame 30 on the detector also gives a second box on it, with no outline
    to fit a 3D box to, where the car's image box was, while the car's own outline lies 3 px aside: the image
    tracker keeps the car's track on the box that gives no fix and starts a new track on the outline."""

    def __init__(self, cal) -> None:
        self.cal = cal

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]:
        corners = box_corners(self.cal, 30.0, 0.0)
        if int(round(t * FPS)) < 30:
            return [outline_detection(corners)]
        box = np.concatenate([corners.min(axis=0), corners.max(axis=0)])
        return [Detection(box=box, score=0.9, cls="car"), outline_detection(corners + np.array([3.0, 0.0]))]


def test_a_new_track_on_a_vehicle_whose_own_track_gives_no_fix_takes_its_id() -> None:
    cal = edge_calibration()
    states = [{v.id: v.x_m for v in st.vehicles} for st in run_states(cal, _DuplicateCamera(cal), PipelineConfig(), 60)]
    (car,) = states[29]
    # One vehicle throughout, the car's id on its own outline's fixes, not two at one place.
    assert all(set(s) == {car} for s in states[29:])
    assert all(abs(s[car] - 30.0) < 0.3 for s in states[29:])
