"""`crashcast synth` and `crashcast synth-suite`: render synthetic scenes with exact truth."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from service.output_folder import OutputPathError
from service.synth.camera import CameraError
from service.synth.scenes import SCENES, SceneError, make_scene


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def synth(
    scene: str = typer.Argument(..., help=f"scene preset: {', '.join(SCENES)}"),
    out: Path = typer.Option(..., "--out", help="output directory (created)"),
    seed: int = typer.Option(0, "--seed", help="random seed: the same seed gives the same scene"),
    duration: float = typer.Option(30.0, "--duration", help="seconds of video"),
    fps: float = typer.Option(25.0, "--fps", help="frames per second"),
    width: int = typer.Option(1920, "--width", help="image width, pixels"),
    height: int = typer.Option(1080, "--height", help="image height, pixels"),
    camera_height: float | None = typer.Option(None, "--camera-height", help="camera height above the road, m"),
    pitch: float | None = typer.Option(None, "--pitch", help="downward tilt, degrees"),
    yaw: float | None = typer.Option(None, "--yaw", help="heading from the road axis, degrees (not 0 or 90)"),
    roll: float | None = typer.Option(None, "--roll", help="image roll, degrees"),
    fov: float | None = typer.Option(None, "--fov", help="horizontal field of view, degrees"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
) -> None:
    """Render a synthetic traffic scene: video.mp4, calibration.json, lines.json, truth.json."""
    from service.synth.render import render_scene

    if scene not in SCENES:
        _fail(f"unknown scene {scene!r}; expected one of: {', '.join(SCENES)}")
    if width < 16 or height < 16 or width > 8192 or height > 8192:
        _fail(f"--width/--height must be between 16 and 8192 pixels, got {width}x{height}")
    cam = {"height_m": camera_height, "pitch_deg": pitch, "yaw_deg": yaw, "roll_deg": roll, "fov_deg": fov}
    try:
        spec = make_scene(scene, seed=seed, duration=duration, fps=fps, width=width, height=height, camera=cam)
        result = render_scene(spec, out, progress=not quiet)
    except (SceneError, CameraError, ValueError, OutputPathError) as err:
        _fail(str(err))
    t = result.truth
    typer.echo(
        json.dumps(
            {
                "out": str(out),
                "scene": scene,
                "frames": result.n_frames,
                "vehicles": len(t.vehicles),
                "collisions": [c.model_dump() for c in t.collisions],
                "stopped": [s.model_dump() for s in t.stopped],
                "render_s": round(result.seconds, 2),
            },
            indent=1,
        )
    )


def synth_suite(
    out: Path = typer.Option(..., "--out", help="output directory; one sub-directory per scene"),
    only: list[str] | None = typer.Option(None, "--only", help="render only these suite scenes (repeatable)"),
    width: int = typer.Option(1920, "--width"),
    height: int = typer.Option(1080, "--height"),
    quiet: bool = typer.Option(False, "--quiet"),
    holdout: bool = typer.Option(
        False, "--holdout", help="the held-out suite: other cameras and seeds, never used to tune crashcast"
    ),
) -> None:
    """Render the evaluation suite (service/synth/suite.py) and write suite.json."""
    from service.synth.suite import render_suite

    try:
        rows = render_suite(out, only=only or None, width=width, height=height, progress=not quiet, holdout=holdout)
    except (SceneError, CameraError, ValueError, OutputPathError) as err:
        _fail(str(err))
    typer.echo(json.dumps({"out": str(out), "scenes": rows}, indent=1))


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app`."""
    app.command("synth")(synth)
    app.command("synth-suite")(synth_suite)
