"""The default pipeline factory: a camera's config -> ``service.pipeline.CameraPipeline`` for the worker.

The worker only needs ``process(frame, t, frame_idx)``; :class:`PipelineProcessor` adds
``annotate(frame, result)`` so the annotated JPEG is drawn only for the frames actually
published as JPEG (a few per second), not for every frame.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from service.calibration import Calibration
from service.calibration_file import check_fits
from service.camera_config import CameraConfig


class ProcessorUnavailableError(RuntimeError):
    """The camera's config cannot be turned into a processor yet (e.g. no calibration); says why."""


class PipelineProcessor:
    """``CameraPipeline`` plus drawing of its result."""

    def __init__(self, pipeline: Any, calibration: Calibration) -> None:
        self.pipeline = pipeline
        self.calibration = calibration
        self._fits: tuple[int, int] | None = None  # the frame size the calibration was found to fit

    def process(self, frame: np.ndarray, t: float, frame_idx: int) -> Any:
        size = (int(frame.shape[1]), int(frame.shape[0]))
        if size != self._fits:
            # A stream whose resolution is not the calibration's (a substream, a reconfigured camera) would
            # be measured wrong in every metre: refused, frame by frame, with the reason in the camera status.
            check_fits(self.calibration.pp, size)
            self._fits = size
        return self.pipeline.process(frame, t, frame_idx)

    def annotate(self, frame: np.ndarray, result: Any) -> np.ndarray:
        from service.annotate import annotate_frame

        return annotate_frame(frame, self.calibration, result, result.alerts)


def _detector() -> Any:
    """``CRASHCAST_DETECTOR``: ``motion`` (the default) or ``onnx`` with ``CRASHCAST_DETECTOR_MODEL``."""
    from service.detect.base import make_detector
    from service.settings import get_settings

    settings = get_settings()
    kind = getattr(settings, "detector", None) or os.environ.get("CRASHCAST_DETECTOR", "motion")
    model = getattr(settings, "detector_model", None) or os.environ.get("CRASHCAST_DETECTOR_MODEL")
    return make_detector(kind, model=str(model)) if kind.strip().lower() == "onnx" else make_detector(kind)


def default_pipeline_factory(config: CameraConfig) -> PipelineProcessor:
    """The camera's calibration, road region, thresholds and speed limit -> its pipeline."""
    calibration = config.calibration_obj()
    if calibration is None:
        raise ProcessorUnavailableError("camera has no calibration yet: PUT /api/v1/cameras/{id}/calibration")
    from service.danger_config import DangerConfig
    from service.pipeline import CameraPipeline, PipelineConfig

    thresholds = dict(config.thresholds)
    if config.speed_limit_kmh is not None:
        thresholds.setdefault("speed_limit_kmh", config.speed_limit_kmh)
    pcfg = PipelineConfig(roi=config.roi, danger=DangerConfig(**thresholds))
    return PipelineProcessor(CameraPipeline(calibration, _detector(), pcfg), calibration)
