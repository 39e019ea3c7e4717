"""The synthetic world: fixed-camera traffic video with exact ground truth.

`SynthCamera` (an independent pinhole camera), `make_scene` (named presets),
`render_scene` (video, calibration, line groups, truth), `load_truth`.
"""

from service.synth.camera import CameraError, SynthCamera
from service.synth.render import RenderResult, render_scene
from service.synth.scenes import SCENES, SceneError, SceneSpec, make_scene
from service.synth.truth import SceneTruth, load_truth

__all__ = [
    "SCENES",
    "CameraError",
    "RenderResult",
    "SceneError",
    "SceneSpec",
    "SceneTruth",
    "SynthCamera",
    "load_truth",
    "make_scene",
    "render_scene",
]
