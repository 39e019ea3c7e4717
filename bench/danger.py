"""Per-frame cost of danger recognition: measures + PET + danger map + events, for 10, 30, 100 vehicles.

    python bench/danger.py [--frames 300] [--counts 10 30 100]

Scenes: six lanes (two directions) over a 250 m view, the vehicles spread evenly along them with
jitter, speeds falling with density (free flow at 10 vehicles, dense at 100), two vehicles
closing fast on their leaders (conflicts, crash predictions), every vehicle with
six prediction horizons (0.12 ... 2 s) and a covariance growing with the horizon, as the
kinematics filter hands them on.  Prints milliseconds per frame (median and 95th percentile).
Target (issue 3): tracking + kinematics + danger under 5 ms at 30 vehicles, so danger < 2.5 ms.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

# bench/ holds scripts named like the project's packages (bench/service.py): import the project, not them.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from service.danger import DangerAnalyzer  # noqa: E402
from service.danger_config import DangerConfig  # noqa: E402
from service.danger_map import danger_map  # noqa: E402
from service.events import EventEngine  # noqa: E402
from service.gaps import pairwise_gaps  # noqa: E402
from service.safety import PetTracker, VehicleBatch, box_footprint, pair_measures  # noqa: E402

HORIZONS = np.array([0.12, 0.24, 0.5, 1.0, 1.5, 2.0])


class Scene:
    def __init__(self, n: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        lanes = np.arange(n) % 6
        self.y = np.where(lanes < 3, 1.75 + 3.5 * lanes, -1.75 - 3.5 * (lanes - 3))
        self.dir = np.where(lanes < 3, 1.0, -1.0)
        per_lane = np.bincount(lanes, minlength=6).max()
        spacing = 250.0 / per_lane
        slot = np.arange(n) // 6
        self.x0 = slot * spacing + rng.uniform(-0.1, 0.1, n) * spacing
        v_free = 30.0 if spacing > 60 else (25.0 if spacing > 30 else 12.0)
        # lanes flow at their own speed; vehicles vary a little about it (followers do not pass
        # through their leaders within the run), and two pairs per scene close fast (a conflict).
        v_lane = v_free + np.array([0.0, 2.0, 4.0, 0.0, 2.0, 4.0])[lanes]
        self.v = (v_lane + rng.normal(0, 0.15, n)) * self.dir
        if n >= 12:
            self.v[6] += 8.0 * self.dir[6]
            self.v[7] += 6.0 * self.dir[7]
        self.ids = np.arange(1, n + 1)
        self.length = rng.uniform(4.0, 5.0, n)
        self.rng = rng

    def batch(self, t: float) -> VehicleBatch:
        x = (self.x0 + self.v * t) % 250.0
        pos = np.stack([x, self.y + self.rng.normal(0, 0.05, len(x))], axis=1)
        vel = np.stack([self.v, np.zeros_like(self.v)], axis=1)
        fp = np.stack(
            [
                box_footprint(p, ln, 1.8, 0.0 if d > 0 else np.pi)
                for p, ln, d in zip(pos, self.length, self.dir, strict=True)
            ]
        )
        b = VehicleBatch.from_kinematics(self.ids, pos, vel, fp, horizons=HORIZONS, sigma0_m=0.1, sigma_rate_mps=0.4)
        # filter-like covariance: longer along the traffic than across it
        b.pred_cov[..., 1, 1] *= 0.3
        return b


def timeit(fn, frames: int) -> tuple[float, float, float]:
    """(median wall ms, p95 wall ms, median CPU ms) per call.

    The CPU time of this thread is what the stage costs when the machine is shared (it leaves out
    the time the scheduler gave to other processes); wall time is what a loaded machine delivers.
    """
    wall, cpu = [], []
    for k in range(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn(k)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    w = np.array(wall[10:]) * 1e3
    c = np.array(cpu[10:]) * 1e3
    return float(np.median(w)), float(np.percentile(w, 95)), float(np.median(c))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--counts", type=int, nargs="+", default=[10, 30, 100])
    args = ap.parse_args()
    cfg = DangerConfig()
    dt = 0.04
    print(f"{'N':>4} {'stage':<22} {'wall median ms':>15} {'wall p95 ms':>12} {'CPU median ms':>14}")
    for n in args.counts:
        bench_count(n, args.frames, cfg, dt)


def bench_count(n: int, frames: int, cfg: DangerConfig, dt: float) -> None:
    scene = Scene(n)
    batches = [scene.batch(k * dt) for k in range(frames)]
    gaps = [pairwise_gaps(b.footprint) for b in batches]
    rows = {}
    rows["gaps (service.gaps)"] = timeit(lambda k: pairwise_gaps(batches[k].footprint), frames)
    rows["pair measures"] = timeit(lambda k: pair_measures(batches[k], cfg, gaps[k]), frames)
    pet = PetTracker(cfg)
    rows["PET grid"] = timeit(lambda k: pet.update(k * dt, batches[k]), frames)
    rows["danger map"] = timeit(lambda k: danger_map(batches[k], cfg), frames)
    an = DangerAnalyzer(cfg)
    measures = [an.update(k, k * dt, batches[k], gaps[k]) for k in range(frames)]
    eng = EventEngine(cfg)
    rows["events"] = timeit(lambda k: eng.step(k, k * dt, batches[k], measures[k]), frames)
    an2 = DangerAnalyzer(cfg)
    eng2 = EventEngine(cfg, analyzer=an2)
    rows["TOTAL incl. gaps"] = timeit(lambda k: eng2.step(k, k * dt, batches[k]), frames)
    for name, (med, p95, cpu) in rows.items():
        print(f"{n:>4} {name:<22} {med:>15.3f} {p95:>12.3f} {cpu:>14.3f}")


if __name__ == "__main__":
    main()
