"""crashcast's speed estimate over a BrnoCompSpeed result's own image tracks.

Each track's image points are projected to the road with the file's calibration, run
through crashcast's road-plane kinematics (``service.kinematics``) frame by frame as the
live service would (all vehicles of a frame in one call), and written back: the filtered
positions as ``posX``/``posY`` (``service.geometry.road_to_image``) and the filtered speed
as ``speed_kmh`` per frame.  The result scores with ``service.brno.evaluate`` like any other.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.brno.data import ResultCar, SystemResult
from service.geometry import image_to_road, road_to_image
from service.kinematics import KinematicsConfig, RoadKinematics, smooth_track


@dataclass(frozen=True)
class RerunStats:
    n_points: int
    n_dropped_above_horizon: int  # points whose ray misses the road (cannot be measured)
    n_dropped_repeated_frame: int  # a second point of a car in the same frame


def rerun_kinematics(
    result: SystemResult,
    fps: float,
    config: KinematicsConfig | None = None,
    offline: bool = False,
) -> tuple[SystemResult, RerunStats]:
    """The same tracks, with crashcast's filtered positions and per-frame speeds.

    ``offline=False`` runs ``RoadKinematics`` causally over the frames (what the live
    service reports at each frame); ``offline=True`` smooths each whole track with
    ``smooth_track`` (forward filter plus backward pass for the Kalman models).
    Points whose speed is not yet known (a track's first observation) get NaN speed.
    """
    cfg = config or KinematicsConfig()
    cal = result.calibration
    cars = result.cars
    n_pts = sum(len(c.frames) for c in cars)
    if not cars:
        return replace(result, cars=()), RerunStats(0, 0, 0)
    counts = np.array([len(c.frames) for c in cars])
    owner = np.repeat(np.arange(len(cars)), counts)
    frames = np.concatenate([c.frames for c in cars])
    road = image_to_road(cal, np.concatenate([c.pos for c in cars]))
    ok = np.all(np.isfinite(road), axis=1)
    # One observation per car and frame: keep the first (a repeated frame has no time step).
    order = np.lexsort((np.arange(n_pts), frames, owner))
    dup = np.zeros(n_pts, dtype=bool)
    same = (owner[order][1:] == owner[order][:-1]) & (frames[order][1:] == frames[order][:-1])
    dup[order[1:][same]] = True
    n_horizon = int((~ok).sum())
    n_dup = int((dup & ok).sum())
    use = ok & ~dup

    pos = np.full((n_pts, 2), np.nan)
    speed = np.full(n_pts, np.nan)
    if offline:
        for c in range(len(cars)):
            idx = np.nonzero(use & (owner == c))[0]
            if idx.size == 0:
                continue
            idx = idx[np.argsort(frames[idx], kind="stable")]
            est = smooth_track(frames[idx] / fps, road[idx], cfg)
            pos[idx] = est.pos
            sp = est.speed.copy()
            if cfg.model == "smooth":
                sp[0] = np.nan  # no velocity before the second observation
            speed[idx] = sp
    else:
        kin = RoadKinematics(cfg)
        idx_all = np.nonzero(use)[0]
        idx_all = idx_all[np.lexsort((owner[idx_all], frames[idx_all]))]
        f_sorted = frames[idx_all]
        cuts = np.flatnonzero(np.diff(f_sorted)) + 1
        last_frame = np.full(len(cars), -np.inf)
        np.maximum.at(last_frame, owner[idx_all], frames[idx_all])
        for grp in np.split(idx_all, cuts):
            f = frames[grp[0]]
            st = kin.update(owner[grp], f / fps, road[grp])
            pos[grp] = st.pos
            speed[grp] = np.where(st.n_obs >= 2, st.speed, np.nan)
            done = owner[grp][last_frame[owner[grp]] == f]
            if done.size:
                kin.forget(done)
    img = np.full((n_pts, 2), np.nan)
    img[use] = road_to_image(cal, pos[use])
    new_cars = []
    for c, car in enumerate(cars):
        sel = np.nonzero((owner == c) & use & np.all(np.isfinite(img), axis=1))[0]
        if sel.size == 0:
            continue
        sel = sel[np.argsort(frames[sel], kind="stable")]
        new_cars.append(ResultCar(car.car_id, frames[sel], img[sel], speed[sel] * 3.6))
    return replace(result, cars=tuple(new_cars)), RerunStats(n_pts, n_horizon, n_dup)
