"""How the road-plane kinematics come to rest after a stop.

A vehicle cruises for 1 s, brakes at a constant deceleration to a standstill and stands for 3 s; its
footprint centre is measured at 25 fps with Gaussian noise.  For each kinematic model, over many
seeds, this prints:

* the overshoot: the lowest velocity along the road after the true stop (a filter that has learnt
  the deceleration carries it past zero; negative is backwards; with noisy fixes the standing
  vehicle's velocity noise adds to it);
* the settling time: how long after the true stop the reported speed stays under 2 km/h, the
  events' `stopped_speed_kmh` (mean, 90th percentile, worst; "never" counts as the 3 s left);
* the speed still reported half a second after the stop (mean of each run's largest).

Run: ``python -m bench.stopping`` (``--seeds 40 --decel 1.5 3 8 --noise 0.05 0.15``).
README's Known limits quotes it for the wrecks that drift after a crash.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from service.kinematics import KinematicsConfig, RoadKinematics

FPS = 25.0
CRUISE_S = 1.0
STAND_S = 3.0
STOPPED_KMH = 2.0  # DangerConfig.stopped_speed_kmh's default


@dataclass
class StopRun:
    overshoot_mps: float  # lowest velocity along the road after the true stop
    settle_s: float  # time after the stop from which the speed stays under STOPPED_KMH
    late_kmh: float  # largest speed reported from 0.5 s after the stop on


def stop_positions(v0: float, decel: float, fps: float = FPS) -> tuple[np.ndarray, np.ndarray, float]:
    """Frame times, true along-road positions and the time of the stop of a cruise-brake-stand run."""
    t_stop = CRUISE_S + v0 / decel
    t = np.arange(int(round((t_stop + STAND_S) * fps))) / fps
    tb = np.clip(t - CRUISE_S, 0.0, v0 / decel)
    x = v0 * np.minimum(t, CRUISE_S) + v0 * tb - 0.5 * decel * tb**2
    return t, x, t_stop


def run_stop(cfg: KinematicsConfig, v0: float, decel: float, noise_m: float, seed: int) -> StopRun:
    """One run through a fresh `RoadKinematics`; the vehicle drives along +x at y = 3 m."""
    rng = np.random.default_rng(seed)
    t, x, t_stop = stop_positions(v0, decel)
    z = np.stack([x, np.full_like(x, 3.0)], axis=1) + rng.normal(0.0, noise_m, (len(t), 2))
    kin = RoadKinematics(cfg)
    vel = np.empty(len(t))
    speed = np.empty(len(t))
    for k in range(len(t)):
        st = kin.update([1], float(t[k]), z[k : k + 1], meas_std=np.array([noise_m]))
        vel[k], speed[k] = st.vel[0, 0], st.speed[0]
    after = t > t_stop
    moving = np.flatnonzero(after & (speed * 3.6 > STOPPED_KMH))
    if not moving.size:
        settle = 0.0
    elif moving[-1] == len(t) - 1:
        settle = STAND_S  # never settled: the whole stand counts
    else:
        settle = float(t[moving[-1] + 1] - t_stop)
    late = t >= t_stop + 0.5
    return StopRun(float(vel[after].min()), float(settle), float(speed[late].max() * 3.6))


def summarise(runs: list[StopRun]) -> dict[str, float]:
    settle = np.array([r.settle_s for r in runs])
    return {
        "overshoot_mps": float(np.mean([r.overshoot_mps for r in runs])),
        "overshoot_worst_mps": float(np.min([r.overshoot_mps for r in runs])),
        "settle_mean_s": float(settle.mean()),
        "settle_p90_s": float(np.percentile(settle, 90)),
        "settle_worst_s": float(settle.max()),
        "late_kmh": float(np.mean([r.late_kmh for r in runs])),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--speed-kmh", type=float, default=72.0, help="speed before braking")
    ap.add_argument("--decel", type=float, nargs="+", default=[1.5, 3.0, 8.0], help="decelerations, m/s²")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.15], help="fix noise, m (std, each axis)")
    ap.add_argument("--models", nargs="+", default=["imm", "ca", "cv", "smooth"])
    a = ap.parse_args(argv)
    if a.seeds < 1 or a.speed_kmh <= 0 or min(a.decel) <= 0 or min(a.noise) <= 0:
        ap.error("--seeds must be >= 1 and --speed-kmh, --decel and --noise > 0")
    print(f"stop from {a.speed_kmh:g} km/h, {a.seeds} seeds a row, {FPS:g} fps; settled: under {STOPPED_KMH:g} km/h")
    print(
        "| model | decel (m/s²) | noise (m) | overshoot (m/s): mean / worst "
        "| settle (s): mean / p90 / worst | speed 0.5 s on (km/h) |"
    )
    print("|---|---|---|---|---|---|")
    for model in a.models:
        cfg = KinematicsConfig(model=model)
        for decel in a.decel:
            for noise in a.noise:
                s = summarise([run_stop(cfg, a.speed_kmh / 3.6, decel, noise, seed) for seed in range(a.seeds)])
                over = f"{s['overshoot_mps']:+.2f} / {s['overshoot_worst_mps']:+.2f}"
                settle = f"{s['settle_mean_s']:.2f} / {s['settle_p90_s']:.2f} / {s['settle_worst_s']:.2f}"
                print(f"| {model} | {decel:g} | {noise:g} | {over} | {settle} | {s['late_kmh']:.2f} |")


if __name__ == "__main__":
    main()
