"""Vehicle detectors behind one protocol (`Detector`), built by name with `make_detector`, and the paper's
three detection filters (`filters`)."""

from service.detect.base import Detector, DetectorError, make_detector
from service.detect.filters import FilterConfig, filter_detections

__all__ = ["Detector", "DetectorError", "FilterConfig", "filter_detections", "make_detector"]
