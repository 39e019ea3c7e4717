"""`crashcast analyze`: the whole per-camera pipeline over one video file, offline."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from pydantic import ValidationError

from service.calibration import CalibrationError
from service.calibration_file import load_calibration
from service.video import VideoError, open_video


def _key_values(items: list[str], flag: str, fail: Callable[[str], None]) -> dict[str, Any]:
    """``KEY=VALUE`` options as a dict, each VALUE read as JSON where it is JSON (else the string)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            fail(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def register(app: typer.Typer) -> None:
    app.command()(analyze)


def analyze(
    video: Path = typer.Argument(..., help="video file"),
    calibration: Path = typer.Option(..., "--calibration", "-c", help="calibration JSON (either form)"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder"),
    detector: str = typer.Option("motion", "--detector", help="motion | onnx"),
    model: Path | None = typer.Option(None, "--model", help="ONNX model file (with --detector onnx)"),
    roi: str | None = typer.Option(None, "--roi", help="road region: JSON list of [x, y] or a file holding one"),
    annotated: Path | None = typer.Option(None, "--annotated", help="write an annotated video here (.mp4)"),
    max_frames: int | None = typer.Option(None, "--max-frames", min=1, help="stop after this many frames"),
    speed_limit: float | None = typer.Option(None, "--speed-limit", help="speed limit km/h (speeding alerts)"),
    detector_option: list[str] = typer.Option(
        [], "--detector-option", help="detector knob KEY=VALUE (repeatable; VALUE as JSON), e.g. work_width=960"
    ),
    threshold: list[str] = typer.Option(
        [],
        "--threshold",
        help="danger threshold KEY=VALUE (repeatable; VALUE as JSON; names as in a camera config's thresholds,"
        " service/danger_config.py), e.g. ttc_s=2.0 or crash_measure=collision",
    ),
    appearance_option: list[str] = typer.Option(
        [],
        "--appearance-option",
        help="appearance-shift knob KEY=VALUE (repeatable; VALUE as JSON; names as in"
        " service/appearance_motion.py AppearanceConfig), e.g. shares=true",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Detect, track, measure, predict and warn over VIDEO; write system.json, states.jsonl,
    alerts.jsonl and timing.json into OUT."""
    from service.analyze import analyze_video, load_roi
    from service.appearance_motion import AppearanceConfig
    from service.danger_config import DangerConfig
    from service.detect.base import DetectorError, make_detector
    from service.output_folder import OutputPathError
    from service.pipeline import PipelineConfig

    def fail(msg: str) -> None:
        typer.echo(f"error: {msg}", err=True)
        raise typer.Exit(2)

    try:
        cap, info = open_video(video)
        cap.release()
    except VideoError as err:
        fail(str(err))
    try:
        cal = load_calibration(calibration, image_size=(info.width, info.height))
        cal.metres_per_unit  # noqa: B018 - raises with a clear message when the scale is missing
    except CalibrationError as err:
        fail(str(err))
    try:
        roi_pts = load_roi(roi)
    except (ValueError, OSError) as err:
        fail(str(err))
    opts = _key_values(detector_option, "--detector-option", fail)
    thresholds = _key_values(threshold, "--threshold", fail)
    if speed_limit:
        thresholds.setdefault("speed_limit_kmh", speed_limit)
    try:
        danger = DangerConfig(**thresholds)
    except ValidationError as err:
        fail("--threshold: " + "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in err.errors()))
    if detector == "onnx":
        if model is None:
            fail("--detector onnx needs --model PATH to an ONNX detection model")
        opts["model"] = str(model)
    elif model is not None:
        fail("--model is only used with --detector onnx")
    try:
        det = make_detector(detector, **opts)
    except (DetectorError, OSError) as err:
        fail(str(err))
    knobs = _key_values(appearance_option, "--appearance-option", fail)
    known = {f.name for f in dataclasses.fields(AppearanceConfig)}
    if unknown := sorted(set(knobs) - known):
        fail(f"--appearance-option: unknown {', '.join(unknown)}; expected one of {', '.join(sorted(known))}")
    try:
        appearance = AppearanceConfig(**knobs)
    except (TypeError, ValueError) as err:
        fail(f"--appearance-option: {err}")
    config = PipelineConfig(roi=roi_pts, danger=danger, appearance=appearance)

    total = info.frames if max_frames is None else min(max_frames, info.frames or max_frames)
    try:
        if quiet:
            summary = analyze_video(video, cal, det, out, config, annotated, max_frames)
        else:
            with typer.progressbar(length=max(total, 1), label=f"analyze {video.name}", file=None) as bar:
                last = [0]

                def progress(done: int, _total: int) -> None:
                    bar.update(done - last[0])
                    last[0] = done

                summary = analyze_video(video, cal, det, out, config, annotated, max_frames, progress)
    except OutputPathError as err:
        fail(str(err))
    typer.echo(
        json.dumps(
            {
                "frames": summary.frames,
                "fps": round(summary.fps, 2),
                "vehicles": summary.vehicles,
                "alerts": summary.alerts,
                "out": str(out),
            }
        )
    )
