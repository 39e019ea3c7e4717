"""A small deterministic moving-vehicle scene with exact truth, for detector tests and benchmarks.

Vehicles are pseudo-3D boxes (three flat-shaded faces and a dark window band) driving along straight
lanes over a textured road with lane dashes; each casts a shadow (the road darkened multiplicatively, as
real shadows do) that reaches beyond its bottom edge and to one side, so a detector that keeps shadows
gets a visibly wrong box.  Sensor noise and a slow global lighting drift are added.  The truth per frame
is every vehicle's exact image box (the bounding box of its drawn polygon, shadow excluded) and whether it
is fully inside the frame and unoccluded.  This is not the synthetic world of `service.synth` (no camera
model, no road geometry); it only exercises 2D detection.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ToyVehicle:
    lane_y: float  # bottom edge of the vehicle's front face, fraction of the frame height
    speed: float  # pixels per second at 1920 px wide (negative: right to left)
    start_s: float  # when its centre crosses the frame edge it starts from
    length: float  # front-face width in pixels at 1920 px wide
    height: float  # front-face height
    depth: float  # oblique depth offset (top/side faces)
    colour: tuple[int, int, int]


@dataclass
class ToyTruth:
    box: np.ndarray  # (4,) x1, y1, x2, y2, exact, full resolution, shadow excluded
    fully_visible: bool  # inside the frame (4 px margin) and not overlapping another vehicle's box
    shadow_bottom: float  # lowest image row the shadow reaches (> box[3])


def default_vehicles(duration_s: float, seed: int = 0) -> list[ToyVehicle]:
    """Four lanes, two each way, vehicles spaced so that they rarely overlap in the image."""
    rng = np.random.default_rng(seed)
    lanes = [(0.36, -260.0), (0.55, -330.0), (0.76, 300.0), (0.95, 380.0)]
    out: list[ToyVehicle] = []
    for lane_y, speed in lanes:
        t = float(rng.uniform(-2.0, 0.5))
        while t < duration_s:
            length = float(rng.uniform(130, 260)) * (0.7 + 0.5 * lane_y)
            colour = tuple(int(c) for c in rng.integers(30, 230, size=3))
            out.append(ToyVehicle(lane_y, speed, t, length, 0.38 * length, 0.22 * length, colour))
            t += (length + float(rng.uniform(260, 700))) / abs(speed) + float(rng.uniform(0.0, 0.8))
    return out


def _background(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    low = cv2.resize(rng.normal(0, 1, (height // 40 + 2, width // 40 + 2)).astype(np.float32), (width, height))
    fine = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 1.2)
    grey = 110 + 14 * low + 9 * fine
    bg = np.stack([grey * 1.02, grey, grey * 0.97], axis=2)
    bg[: int(0.22 * height)] = np.array([175.0, 150.0, 120.0]) + 10 * low[: int(0.22 * height), :, None]
    for lane_y in (0.44, 0.645, 0.85):  # dashed lane markings
        y = int(lane_y * height)
        for x in range(0, width, width // 12):
            cv2.rectangle(bg, (x, y - 2), (x + width // 24, y + 2), (225, 225, 225), -1)
    return np.clip(bg, 0, 255).astype(np.uint8)


def _vehicle_polygons(v: ToyVehicle, t: float, width: int, height: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Faces (front, top, side, window) and shadow polygon of vehicle `v` at time `t`, frame pixels."""
    s = width / 1920.0
    length, h, d = v.length * s, v.height * s, v.depth * s
    travel = v.speed * s * (t - v.start_s)
    cx = (width + length) - travel if v.speed < 0 else -length + travel
    x1, y2 = cx - length / 2, v.lane_y * height
    x2, y1 = x1 + length, y2 - h
    dx, dy = 0.35 * d, -0.6 * d  # back of the box: up and to the right
    front = np.array([[x1, y1], [x2, y1], [x2, y2], [x1, y2]])
    top = np.array([[x1, y1], [x2, y1], [x2 + dx, y1 + dy], [x1 + dx, y1 + dy]])
    side = np.array([[x2, y1], [x2 + dx, y1 + dy], [x2 + dx, y2 + dy], [x2, y2]])
    window = np.array(
        [
            [x1 + 0.12 * length, y1 + 0.12 * h],
            [x2 - 0.12 * length, y1 + 0.12 * h],
            [x2 - 0.12 * length, y1 + 0.45 * h],
            [x1 + 0.12 * length, y1 + 0.45 * h],
        ]
    )
    # shadow: the footprint pushed down-left by the sun, reaching 0.25 h below the bottom edge
    sx, sy = -0.3 * length, 0.25 * h
    shadow = np.array([[x1 + sx, y2 + sy], [x2 + sx, y2 + sy], [x2 + dx, y2 + dy], [x1 + dx, y2 + dy]])
    shadow = np.vstack([shadow, [[x1, y2 - 0.2 * h], [x2, y2 - 0.2 * h]]])
    shadow = cv2.convexHull(shadow.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    return [front, top, side, window], shadow


def render_toy_scene(
    width: int = 1920,
    height: int = 1080,
    duration_s: float = 10.0,
    fps: float = 25.0,
    seed: int = 0,
    vehicles: list[ToyVehicle] | None = None,
    noise_sigma: float = 2.0,
    lighting_drift: float = 0.08,
) -> Iterator[tuple[np.ndarray, float, list[ToyTruth]]]:
    """Yield (frame BGR uint8, t seconds, truth per vehicle overlapping the frame) for every frame."""
    rng = np.random.default_rng(seed)
    vehicles = default_vehicles(duration_s, seed) if vehicles is None else vehicles
    bg = _background(width, height, rng).astype(np.float32)
    noises = [rng.normal(0, noise_sigma, (height, width, 1)).astype(np.float32) for _ in range(6)]
    n_frames = int(round(duration_s * fps))
    for i in range(n_frames):
        t = i / fps
        frame = bg.copy()
        shade = np.ones((height, width), np.float32)
        drawn: list[tuple[list[np.ndarray], ToyVehicle]] = []
        truths: list[ToyTruth] = []
        for v in vehicles:
            faces, shadow = _vehicle_polygons(v, t, width, height)
            allpts = np.round(np.vstack(faces[:3]))  # the pixels fillPoly paints: rounded vertices, inclusive
            box = np.array([allpts[:, 0].min(), allpts[:, 1].min(), allpts[:, 0].max(), allpts[:, 1].max()])
            if box[2] < 0 or box[0] >= width:
                continue
            cv2.fillPoly(shade, [np.round(shadow).astype(np.int32)], 0.55)
            drawn.append((faces, v))
            clipped = np.array([max(box[0], 0), max(box[1], 0), min(box[2], width - 1), min(box[3], height - 1)])
            inside = box[0] >= 4 and box[1] >= 4 and box[2] <= width - 5 and box[3] <= height - 5
            truths.append(ToyTruth(clipped, bool(inside), float(shadow[:, 1].max())))
        frame *= shade[:, :, None]
        for faces, v in drawn:
            c = np.array(v.colour, np.float64)
            for poly, gain in zip(faces, (1.0, 1.25, 0.7, 0.35), strict=True):
                col = tuple(float(x) for x in np.clip(c * gain, 0, 255))
                cv2.fillPoly(frame, [np.round(poly).astype(np.int32)], col)
        boxes = np.array([tr.box for tr in truths]).reshape(-1, 4)
        for k, tr in enumerate(truths):  # occlusion: overlap with any other vehicle's box
            others = np.delete(boxes, k, axis=0)
            ov = (np.minimum(others[:, 2], tr.box[2]) > np.maximum(others[:, 0], tr.box[0])) & (
                np.minimum(others[:, 3], tr.box[3]) > np.maximum(others[:, 1], tr.box[1])
            )
            tr.fully_visible = tr.fully_visible and not bool(ov.any())
        gain = 1.0 - lighting_drift * t / max(duration_s, 1e-9)
        frame = frame * gain + noises[i % len(noises)]
        yield np.clip(frame, 0, 255).astype(np.uint8), t, truths
