"""The detector protocol and the factory that builds a detector from its name and config."""

from __future__ import annotations

import inspect
from typing import Any, Protocol, runtime_checkable

import numpy as np

from service.types import Detection

DETECTOR_KINDS = ("motion", "onnx")


class DetectorError(ValueError):
    """A detector was configured or fed with something it cannot use; the message says what was expected."""


@runtime_checkable
class Detector(Protocol):
    """Frame in, vehicles out.

    `frame` is one full-resolution BGR uint8 image (H, W, 3) and `t` its timestamp in seconds (monotonic
    within one stream; detectors that learn over time use it rather than frame counts, so dropped frames
    do no harm).  Every returned `Detection` is in full-resolution pixels: `box` (x1, y1, x2, y2),
    `score` in [0, 1], `cls` one of car/bus/truck/motorcycle and `contour` (K, 2) float, the vehicle's
    outline (mask contour, or the four box corners for detect-only models).

    A detector may also offer ``prepare(frame)``: the per-frame work that needs none of its state (e.g.
    downscaling), which a caller may run ahead, in another thread, and pass back as
    ``detect(frame, t, prepared=...)``; the detections are the same as ``detect(frame, t)``'s.
    """

    def detect(self, frame: np.ndarray, t: float) -> list[Detection]: ...


def check_frame(frame: np.ndarray) -> np.ndarray:
    """Reject anything that is not an (H, W, 3) uint8 image, with a message saying what was expected."""
    if not isinstance(frame, np.ndarray):
        raise DetectorError(f"frame must be a numpy array (H, W, 3) BGR uint8, got {type(frame).__name__}")
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise DetectorError(f"frame must be (H, W, 3) BGR uint8, got shape {frame.shape} dtype {frame.dtype}")
    if frame.shape[0] < 8 or frame.shape[1] < 8:
        raise DetectorError(f"frame is too small to detect anything: {frame.shape[1]}x{frame.shape[0]} pixels")
    return frame


def box_contour(box: np.ndarray) -> np.ndarray:
    """The four corners of an (x1, y1, x2, y2) box as a (4, 2) float contour, clockwise in image axes."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return np.array([[x1, y1], [x2, y1], [x2, y2], [x1, y2]], dtype=np.float64)


def make_detector(kind: str, **config: Any) -> Detector:
    """Build a detector by name: ``motion`` (background subtraction, no weights) or ``onnx`` (``model=PATH``).

    `config` goes to the detector's constructor (see `MotionDetector` and `OnnxDetector` for the knobs);
    an unknown kind or knob is a `DetectorError` naming what is accepted.
    """
    name = kind.strip().lower()
    if name == "motion":
        from service.detect.motion import MotionDetector

        cls: Any = MotionDetector
    elif name == "onnx":
        from service.detect.onnx_models import OnnxDetector

        cls = OnnxDetector
        if config.get("model") in (None, ""):
            raise DetectorError(
                "the onnx detector needs a model file: make_detector('onnx', model='path/to/model.onnx')"
            )
    else:
        raise DetectorError(f"unknown detector kind {kind!r}; expected one of {', '.join(DETECTOR_KINDS)}")
    accepted = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    unknown = sorted(set(config) - set(accepted))
    if unknown:
        raise DetectorError(f"unknown {name} detector option(s) {unknown}; accepted options: {', '.join(accepted)}")
    return cls(**config)
