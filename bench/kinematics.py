"""Benchmark of the tracker and the road-plane kinematics.

Prints:
* per-frame cost of ``Tracker.update`` and of ``RoadKinematics.update`` + ``predict`` at 10, 30
  and 100 vehicles;
* speed error and position-prediction error (0.12 s, 0.24 s, 1 s) and the 95 % ellipse
  coverage of each kinematic model on the same realistic noisy trajectories, and the winner;
* the same on the synthetic world's ground truth: short scenes rendered with ``service.synth``
  (no video), or ``--truth DIR/truth.json``; ``--no-synth`` skips it.

Run: ``python bench/kinematics.py`` (``--vehicles 400 --seed 1`` to change the sample).

The trajectories are physics, not a scene: speeds 40-130 km/h, traffic acceleration noise
(Ornstein-Uhlenbeck, 0.3 m/s^2 RMS, 3 s), hard braking at 6-9 m/s^2 with a 15-25 m/s^3 onset,
moderate accelerations, minimum-jerk lane changes of 3.5 m over 3-6 s.  The measurement is a
3D-box footprint centre: 0.1-0.3 m noise along the road (half of it across), part white, part
correlated from frame to frame (box jitter is slow), 0.5 % gross outliers (merged boxes) and
5 % missed detections; 25 fps.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.kinematics import KinematicsConfig, RoadKinematics  # noqa: E402
from service.tracking import Tracker, TrackerConfig  # noqa: E402
from service.types import Detection  # noqa: E402

HORIZONS = (0.12, 0.24, 1.0)
CHI2_95_2D = 5.991


# ---------------------------------------------------------------------------- trajectories
def simulate(n: int, seed: int, fps: float = 25.0, sub: int = 10) -> dict:
    """Truth (n, T, ...) sampled at frame times, from a fine (sub-step) integration."""
    rng = np.random.default_rng(seed)
    dur = 8.0
    T = int(dur * fps) + 1
    dtf = 1.0 / (fps * sub)
    Tf = (T - 1) * sub + 1
    tf = np.arange(Tf) * dtf
    v0 = rng.uniform(40, 130, n) / 3.6
    kind = rng.choice(["cruise", "brake", "accel", "lane"], size=n, p=[0.45, 0.2, 0.15, 0.2])
    # Along-road acceleration: OU noise + manoeuvres.
    a = np.zeros((n, Tf))
    tau, sig = 3.0, 0.3
    phi = np.exp(-dtf / tau)
    w = rng.normal(0, sig * np.sqrt(1 - phi**2), (n, Tf))
    for k in range(1, Tf):
        a[:, k] = phi * a[:, k - 1] + w[:, k]
    t0 = rng.uniform(1.5, 5.0, n)
    for i in np.flatnonzero(kind == "brake"):
        amax = rng.uniform(6, 9)
        jerk = rng.uniform(15, 25)
        hold = rng.uniform(1.0, 2.5)
        ramp = np.clip((tf - t0[i]) * jerk, 0, amax)
        ramp[tf > t0[i] + hold] = np.clip(amax - (tf[tf > t0[i] + hold] - t0[i] - hold) * jerk, 0, amax)
        a[i] -= ramp
    for i in np.flatnonzero(kind == "accel"):
        amax = rng.uniform(1.5, 3.0)
        d = rng.uniform(2, 4)
        s = np.clip((tf - t0[i]) / d, 0, 1)
        a[i] += amax * np.sin(np.pi * s) ** 2
    v = v0[:, None] + np.cumsum(a, axis=1) * dtf
    v = np.maximum(v, 0.0)  # braking ends at standstill
    x = np.cumsum(v, axis=1) * dtf
    x -= x[:, :1]
    x += rng.uniform(-60, 0, n)[:, None]
    y = np.tile(rng.choice([-5.25, -1.75, 1.75, 5.25], n)[:, None], (1, Tf))
    for i in np.flatnonzero(kind == "lane"):
        d = rng.uniform(3, 6)
        s = np.clip((tf - t0[i]) / d, 0, 1)
        y[i] += rng.choice([-3.5, 3.5]) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vy = np.gradient(y, dtf, axis=1)
    idx = np.arange(T) * sub
    return {
        "t": idx * dtf,
        "pos": np.stack([x[:, idx], y[:, idx]], -1),
        "vel": np.stack([v[:, idx], vy[:, idx]], -1),
        "kind": kind,
    }


def measure(truth: dict, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy footprint centres (n,T,2) and a seen mask (n,T)."""
    rng = np.random.default_rng(seed + 1000)
    n, T, _ = truth["pos"].shape
    sx = rng.uniform(0.1, 0.3, n)
    std = np.stack([sx, 0.5 * sx], -1)  # (n,2)
    rho = 0.9
    white = rng.normal(0, 1, (n, T, 2)) * np.sqrt(0.7)
    e = rng.normal(0, 1, (n, T, 2)) * np.sqrt(0.3 * (1 - rho**2))
    corr = np.zeros((n, T, 2))
    corr[:, 0] = rng.normal(0, np.sqrt(0.3), (n, 2))
    for k in range(1, T):
        corr[:, k] = rho * corr[:, k - 1] + e[:, k]
    z = truth["pos"] + (white + corr) * std[:, None, :]
    out = rng.random((n, T)) < 0.005
    z[..., 0] += np.where(out, rng.choice([-1.0, 1.0], (n, T)) * rng.uniform(0.8, 1.5, (n, T)), 0.0)
    seen = rng.random((n, T)) > 0.05
    seen[:, :2] = True
    return z, seen


# ---------------------------------------------------------------------------- evaluation
def evaluate(cfg: KinematicsConfig, truth: dict, z: np.ndarray, seen: np.ndarray, min_obs: int = 5) -> dict:
    n, T, _ = z.shape
    kin = RoadKinematics(cfg)
    t = truth["t"]
    fps_step = np.median(np.diff(t))
    hsteps = [int(round(h / fps_step)) for h in HORIZONS]
    sp_err, vmean_est = [], [[] for _ in range(n)]
    pe = {h: [] for h in HORIZONS}
    cov_in = {h: [] for h in HORIZONS}
    ids_all = np.arange(n)
    for k in range(T):
        ids = ids_all[seen[:, k]]
        st = kin.update(ids, t[k], z[ids, k])
        ok = st.n_obs >= min_obs
        true_speed = np.linalg.norm(truth["vel"][ids, k], axis=1)
        sp_err.append(np.abs(st.speed[ok] - true_speed[ok]) * 3.6)
        for i, s in zip(ids[ok].tolist(), st.speed[ok].tolist(), strict=True):
            vmean_est[i].append(s)
        mean, cov = kin.predict(HORIZONS, ids)
        for j, (h, hs) in enumerate(zip(HORIZONS, hsteps, strict=True)):
            if k + hs >= T:
                continue
            err = truth["pos"][ids[ok], k + hs] - mean[ok, j]
            pe[h].append(np.linalg.norm(err, axis=1))
            c = cov[ok, j]
            m2 = np.einsum("ni,nij,nj->n", err, np.linalg.inv(c), err)
            cov_in[h].append(m2 <= CHI2_95_2D)
    sp = np.concatenate(sp_err)
    true_mean = np.linalg.norm(truth["vel"], axis=2).mean(axis=1)
    veh = np.array([abs(np.mean(v) - tm) * 3.6 for v, tm in zip(vmean_est, true_mean, strict=True) if v])
    res = {
        "speed_mean": float(sp.mean()),
        "speed_median": float(np.median(sp)),
        "speed_p95": float(np.percentile(sp, 95)),
        "veh_mean_speed": float(veh.mean()),
    }
    for h in HORIZONS:
        e = np.concatenate(pe[h])
        res[f"pos@{h}"] = float(e.mean())
        res[f"pos_med@{h}"] = float(np.median(e))
        res[f"cov95@{h}"] = float(np.concatenate(cov_in[h]).mean())
    return res


def synth_series(path: Path | None, scenes: tuple[str, ...], seconds: float) -> list[dict]:
    """Per-vehicle truth series (frame, t, pos, speed) from the synthetic world's truth.json.

    ``path``: an existing truth.json (or scene dir); otherwise render short scenes (no video) with
    ``service.synth`` at 640x360 -- positions and speeds do not depend on the image size.
    """
    from service.synth import load_truth, make_scene, render_scene

    truths = []
    if path is not None:
        truths.append(load_truth(path))
    else:
        import tempfile

        for i, name in enumerate(scenes):
            with tempfile.TemporaryDirectory() as d:
                spec = make_scene(name, seed=100 + i, duration=seconds, width=640, height=360)
                render_scene(spec, d, progress=False, write_video=False)
                truths.append(load_truth(d))
    out = []
    for tr in truths:
        for v in tr.vehicles:
            if len(v.t) >= 10:
                out.append(
                    {
                        "frame": np.asarray(v.frame),
                        "t": np.asarray(v.t),
                        "pos": np.stack([v.x_m, v.y_m], -1),
                        "speed": np.asarray(v.speed_kmh) / 3.6,
                        "scene": tr.scene,
                    }
                )
    return out


def evaluate_series(cfg: KinematicsConfig, series: list[dict], seed: int, min_obs: int = 5) -> dict:
    """Same metrics as ``evaluate`` on per-vehicle series that start and end at any frame."""
    rng = np.random.default_rng(seed)
    noisy = []
    for s in series:  # the same footprint-centre noise model as the simulation
        T = s["t"].size
        sx = rng.uniform(0.1, 0.3)
        std = np.array([sx, 0.5 * sx])
        corr = np.zeros((T, 2))
        corr[0] = rng.normal(0, np.sqrt(0.3), 2)
        for k in range(1, T):
            corr[k] = 0.9 * corr[k - 1] + rng.normal(0, np.sqrt(0.3 * (1 - 0.81)), 2)
        z = s["pos"] + (rng.normal(0, np.sqrt(0.7), (T, 2)) + corr) * std
        seen = rng.random(T) > 0.05
        seen[:2] = True
        noisy.append((z, seen))
    frames = np.unique(np.concatenate([s["frame"] for s in series]))
    kin = RoadKinematics(cfg)
    sp, pe, inside = [], {h: [] for h in HORIZONS}, {h: [] for h in HORIZONS}
    index = [dict(zip(s["frame"].tolist(), range(s["frame"].size), strict=True)) for s in series]
    for f in frames.tolist():
        ids, ks = [], []
        for i, ix in enumerate(index):
            k = ix.get(f)
            if k is not None and noisy[i][1][k]:
                ids.append(i)
                ks.append(k)
        if not ids:
            continue
        ids_a = np.array(ids)
        t = series[ids[0]]["t"][ks[0]]
        st = kin.update(ids_a, t, np.stack([noisy[i][0][k] for i, k in zip(ids, ks, strict=True)]))
        mean, cov = kin.predict(HORIZONS, ids_a)
        for j, (i, k) in enumerate(zip(ids, ks, strict=True)):
            if st.n_obs[j] < min_obs:
                continue
            s = series[i]
            sp.append(abs(st.speed[j] - s["speed"][k]) * 3.6)
            for hj, h in enumerate(HORIZONS):
                th = s["t"][k] + h
                if th > s["t"][-1]:
                    continue
                truth = np.array([np.interp(th, s["t"], s["pos"][:, 0]), np.interp(th, s["t"], s["pos"][:, 1])])
                e = truth - mean[j, hj]
                pe[h].append(float(np.linalg.norm(e)))
                inside[h].append(float(e @ np.linalg.solve(cov[j, hj], e)) <= CHI2_95_2D)
    sp_a = np.asarray(sp)
    res = {"speed_mean": float(sp_a.mean()), "speed_median": float(np.median(sp_a))}
    for h in HORIZONS:
        res[f"pos@{h}"] = float(np.mean(pe[h]))
        res[f"cov95@{h}"] = float(np.mean(inside[h]))
    return res


# ---------------------------------------------------------------------------- cost
def cost_tracker(n: int, frames: int = 200, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    pos = rng.uniform([0, 0], [1800, 1000], (n, 2))
    vel = rng.uniform(-8, 8, (n, 2))
    size = rng.uniform(40, 160, (n, 2))
    tr = Tracker(TrackerConfig())
    times = []
    for f in range(frames):
        p = pos + vel * f + rng.normal(0, 1.0, (n, 2))
        dets = [
            Detection(box=np.r_[p[i] - size[i] / 2, p[i] + size[i] / 2], score=float(rng.uniform(0.3, 1.0)), cls="car")
            for i in range(n)
        ]
        t0 = time.thread_time()
        tr.update(dets, t=f / 25.0)
        times.append(time.thread_time() - t0)
    return float(np.median(times[20:]) * 1e3)


def cost_kinematics(n: int, model: str, frames: int = 300) -> float:
    rng = np.random.default_rng(0)
    kin = RoadKinematics(KinematicsConfig(model=model))
    ids = np.arange(n)
    v = rng.uniform(10, 30, n)
    times = []
    for f in range(frames):
        t = f / 25.0
        xy = np.stack([v * t, np.zeros(n)], -1) + rng.normal(0, 0.2, (n, 2))
        t0 = time.thread_time()
        kin.update(ids, t, xy)
        kin.predict((0.12, 0.24))
        times.append(time.thread_time() - t0)
    return float(np.median(times[20:]) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--truth", type=Path, default=None, help="a synthetic world truth.json or scene dir")
    ap.add_argument("--no-synth", action="store_true", help="skip rendering synthetic scenes")
    ap.add_argument("--synth-seconds", type=float, default=20.0, help="length of each rendered scene")
    args = ap.parse_args()

    # CPU time of this thread (time.thread_time), not wall time: the benchmark machine is shared,
    # and wall time there mostly measures the neighbours.
    print("== per-frame cost (median CPU ms of this thread) ==")
    print(f"{'vehicles':>8} {'tracker':>9} {'kin cv':>8} {'kin ca':>8} {'kin smooth':>10} {'kin imm':>8}")
    for n in (10, 30, 100):
        tr = cost_tracker(n)
        ks = [cost_kinematics(n, m) for m in ("cv", "ca", "smooth", "imm")]
        print(f"{n:>8} {tr:>9.3f} {ks[0]:>8.3f} {ks[1]:>8.3f} {ks[2]:>10.3f} {ks[3]:>8.3f}")

    truth = simulate(args.vehicles, args.seed)
    z, seen = measure(truth, args.seed)
    kinds = truth["kind"]
    print(
        f"\n== accuracy on {args.vehicles} simulated vehicles, 25 fps, 8 s each "
        f"({', '.join(f'{k} {np.sum(kinds == k)}' for k in np.unique(kinds))}) =="
    )
    cols = ["speed_mean", "speed_median", "speed_p95", "veh_mean_speed"]
    cols += [f"pos@{h}" for h in HORIZONS] + [f"cov95@{h}" for h in HORIZONS]
    head = "speed km/h: mean median p95 | per-veh mean | pos err m @0.12 0.24 1.0 | 95% ellipse cover @0.12 0.24 1.0"
    print(head)
    results = {}
    for m in ("smooth", "cv", "ca", "imm"):
        r = evaluate(KinematicsConfig(model=m), truth, z, seen)
        results[m] = r
        print(f"{m:>7}: " + " ".join(f"{r[c]:.3f}" for c in cols))
    # Winner: speed error and short-horizon prediction error, the figures the pipeline is judged on.
    score = {m: r["speed_mean"] / 0.7 + r["pos@0.12"] / 0.15 for m, r in results.items()}
    best = min(score, key=score.get)
    print(
        f"winner (speed_mean/0.7 + pos@0.12/0.15, lower is better): {best}  scores: "
        + ", ".join(f"{m} {s:.2f}" for m, s in score.items())
    )

    # Scenario breakdown.
    for k in np.unique(kinds):
        sel = kinds == k
        sub = {
            key: (val[sel] if isinstance(val, np.ndarray) and val.ndim >= 1 and len(val) == len(kinds) else val)
            for key, val in truth.items()
        }
        line = []
        for m in ("smooth", "cv", "ca", "imm"):
            r = evaluate(KinematicsConfig(model=m), sub, z[sel], seen[sel])
            line.append(f"{m} speed {r['speed_mean']:.2f} pos@0.12 {r['pos@0.12']:.3f} pos@1 {r['pos@1.0']:.2f}")
        print(f"  {k:>6}: " + " | ".join(line))

    if args.no_synth and args.truth is None:
        return
    try:
        series = synth_series(args.truth, ("following", "rear_end", "sideswipe"), args.synth_seconds)
    except Exception as err:  # the synthetic world is optional here: report, do not fail the benchmark
        print(f"\nsynthetic world unavailable ({type(err).__name__}: {err})")
        return
    src = args.truth if args.truth is not None else "service.synth scenes following, rear_end, sideswipe"
    print(f"\n== synthetic-world truth ({src}: {len(series)} vehicles), same noise model ==")
    print("speed km/h: mean median | pos err m @0.12 0.24 1.0 | 95% ellipse cover @0.12 0.24 1.0")
    keys = ["speed_mean", "speed_median"] + [f"pos@{h}" for h in HORIZONS] + [f"cov95@{h}" for h in HORIZONS]
    for m in ("smooth", "cv", "ca", "imm"):
        r = evaluate_series(KinematicsConfig(model=m), series, args.seed)
        print(f"{m:>7}: " + " ".join(f"{r[k]:.3f}" for k in keys))


if __name__ == "__main__":
    main()
