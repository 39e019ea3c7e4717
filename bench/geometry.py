"""Speed of the measuring core: projection, all-pairs gaps, 3D boxes.

    python bench/geometry.py [--points 1000000] [--repeat 7]

Prints points projected per second (image -> road, road -> image; target 10 million/s),
the all-pairs gaps of 50 vehicles (target under 1 ms) and 3D boxes per second (one call
per vehicle, and one batched call per frame).  Each figure is the best of ``--repeat``
runs (the least disturbed by other work on the machine); the median is shown beside it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np

from service.box3d import box3d_from_contour, boxes3d_from_contours
from service.gaps import pairwise_gaps
from service.geometry import image_to_road, road_to_image
from service.synth.camera import SynthCamera


def timed(fn: Callable[[], object], repeat: int, inner: int = 1) -> tuple[float, float, float]:
    """(best, median, best CPU) seconds per call of ``fn``.

    The CPU time (this process only) is less disturbed than the wall clock when other work
    shares the cores; both are printed.
    """
    fn()  # warm caches and lazy imports
    runs, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(inner):
            fn()
        runs.append((time.perf_counter() - t0) / inner)
        cpu.append((time.process_time() - c0) / inner)
    return min(runs), statistics.median(runs), min(cpu)


def traffic_footprints(rng: np.random.Generator, n: int) -> np.ndarray:
    """n vehicles in 4 lanes over about 150 m: cars, vans and trucks, some close together."""
    lengths = rng.choice([4.5, 5.5, 12.0], n, p=[0.7, 0.2, 0.1])
    widths = np.where(lengths > 10, 2.55, 1.85)
    lane = rng.integers(0, 4, n)
    x = np.sort(rng.uniform(0, 150, n))
    y = lane * 3.5 + rng.normal(0, 0.3, n)
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    return np.stack([x, y], axis=1)[:, None, :] + corners[None] * np.stack([lengths, widths], axis=1)[:, None, :]


def vehicle_contours(rng: np.random.Generator, cam: SynthCamera, n: int) -> list[np.ndarray]:
    """Rasterised box silhouettes traced with cv2.findContours, as a detector delivers them."""
    out: list[np.ndarray] = []
    while len(out) < n:
        uv = rng.uniform([200, 500], [1720, 1000], (1, 2))
        g = cam.image_to_ground(uv)[0]
        if not np.all(np.isfinite(g)):
            continue
        length, width, height = [(4.5, 1.8, 1.5), (5.5, 2.1, 2.4), (12.0, 2.55, 4.0)][len(out) % 3]
        xs, ys = g[0] + np.array([-length, length]) / 2, g[1] + np.array([-width, width]) / 2
        world = np.array([[x, y, z] for z in (0.0, height) for y in ys for x in xs])
        img = cam.project(world)
        if not np.all(np.isfinite(img)) or img.min() < 0 or np.any(img.max(axis=0) > [1919, 1079]):
            continue
        mask = np.zeros((1080, 1920), np.uint8)
        hull = cv2.convexHull(img.astype(np.float32)).reshape(-1, 2)
        cv2.fillPoly(mask, [np.round(hull * 256).astype(np.int32)], 255, shift=8)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        out.append(max(contours, key=cv2.contourArea))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000, help="points per projection call")
    ap.add_argument("--repeat", type=int, default=7, help="timed runs per figure (best and median shown)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cam = SynthCamera(height_m=10.0, pitch_deg=20.0, yaw_deg=25.0, roll_deg=3.0, fov_deg=60.0)
    cal = cam.calibration()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.2f}; numpy {np.__version__}")

    n = args.points
    uv = rng.uniform([0, 0], [1920, 1080], (n, 2))
    road = image_to_road(cal, uv)
    xy = road[np.all(np.isfinite(road), axis=1)]
    xy = np.resize(xy, (n, 2))
    xyz = np.column_stack([xy, rng.uniform(0, 4, n)])
    print(f"\nprojection, {n:,} points a call (target 10 million/s):")
    for name, fn in [
        ("image -> road", lambda: image_to_road(cal, uv)),
        ("road -> image (x, y)", lambda: road_to_image(cal, xy)),
        ("road -> image (x, y, z)", lambda: road_to_image(cal, xyz)),
    ]:
        best, med, cpu = timed(fn, args.repeat)
        print(f"  {name:<24} {n / best / 1e6:7.1f} M points/s   (median {n / med / 1e6:.1f}, CPU {n / cpu / 1e6:.1f})")

    fp = traffic_footprints(rng, 50)
    print("\ngaps, all pairs of 50 vehicles (1225 pairs, target < 1 ms):")
    dense = traffic_footprints(rng, 50) * [0.3, 1.0]  # 50 vehicles in 45 m: many touching
    for name, f in [("4 lanes, 150 m", fp), ("jammed (many overlaps)", dense)]:
        best, med, cpu = timed(lambda f=f: pairwise_gaps(f), args.repeat, inner=50)
        print(f"  {name:<24} {best * 1e3:7.3f} ms          (median {med * 1e3:.3f}, CPU {cpu * 1e3:.3f})")

    contours = vehicle_contours(rng, cam, 60)
    assert all(b is not None for b in boxes3d_from_contours(contours, cal)[0])
    k = len(contours)
    print(f"\n3D boxes from 1080p contours ({np.mean([len(c) for c in contours]):.0f} points each on average):")
    for name, fn in [
        ("one call per vehicle", lambda: [box3d_from_contour(c, cal) for c in contours]),
        (f"one call per frame ({k})", lambda: boxes3d_from_contours(contours, cal)),
    ]:
        best, med, cpu = timed(fn, args.repeat)
        print(f"  {name:<24} {k / best:9,.0f} boxes/s   (median {k / med:,.0f}, CPU {k / cpu:,.0f})")


if __name__ == "__main__":
    main()
