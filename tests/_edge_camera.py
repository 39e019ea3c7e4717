"""What the tests with a detector at the camera's edge share: one test camera, vehicles' box outlines as
the detections a perfect detector would give, and the pipeline run over blank frames."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from service.calibration import Calibration
from service.geometry import road_to_image
from service.pipeline import CameraPipeline, PipelineConfig
from service.schemas import FrameState
from service.synth.camera import SynthCamera
from service.synth.vehicles import boxes3d, footprints
from service.types import Detection

FPS = 25.0
W, H = 1280, 720


def edge_calibration() -> Calibration:
    """The tests' camera: 8 m up, 20° down, 8° yaw, 60° field of view, 1280 x 720."""
    return SynthCamera(width=W, height=H, height_m=8.0, pitch_deg=20.0, yaw_deg=-8.0, fov_deg=60.0).calibration()


def box_corners(cal: Calibration, x: float, y: float, length: float = 4.5, width: float = 1.8) -> np.ndarray:
    """Image corners (8, 2) of a road-aligned box ``length`` x ``width`` x 1.5 m standing at (x, y)."""
    fp = footprints(np.array([x]), np.array([y]), np.zeros(1), length, width)
    return road_to_image(cal, boxes3d(fp, np.array([1.5]))[0])


def outline_detection(pts: np.ndarray) -> Detection:
    """The detection of the silhouette whose points are ``pts`` (N, 2): its hull and its box."""
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    return Detection(box=np.concatenate([pts.min(axis=0), pts.max(axis=0)]), score=0.9, cls="car", contour=hull)


def run_states(cal: Calibration, detector: object, config: PipelineConfig, n_frames: int) -> Iterator[FrameState]:
    """The pipeline's frame states over ``n_frames`` blank frames at `FPS`, ``detector`` seeing the road."""
    pipe = CameraPipeline(cal, detector, config)
    frame = np.zeros((H, W, 3), np.uint8)
    for k in range(n_frames):
        yield pipe.process(frame, k / FPS, k).state
