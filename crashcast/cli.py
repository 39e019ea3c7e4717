"""`crashcast` command line (typer).  Each command is a thin shell over service/."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import typer

from crashcast import cmd_analyze, cmd_brno, cmd_evalcmd, cmd_service_cmds, cmd_synth, cmd_up, cmd_worker
from service.calibration import CalibrationError
from service.calibration_file import calibration_from_dict, load_calibration
from service.geometry import road_distance

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except OSError as err:
        _fail(f"cannot read {path}: {err.strerror}")
    except json.JSONDecodeError as err:
        _fail(f"{path} is not valid JSON: {err.msg} at line {err.lineno}")
    return None


@app.command()
def calibrate(
    lines: Path = typer.Argument(..., help="line groups JSON (lines_u, lines_v, reference)"),
) -> None:
    """Calibrate from line groups; print {vp1, vp2, pp, scale, focal} as JSON."""
    try:
        cal = calibration_from_dict(_read_json(lines))
    except CalibrationError as err:
        _fail(str(err))
    typer.echo(json.dumps(cal.to_dict(), indent=1))


@app.command()
def measure(
    calibration: Path = typer.Argument(..., help="calibration JSON (either form)"),
    pairs: Path = typer.Argument(..., help='JSON {"pairs": [[x1, y1, x2, y2], ...]}'),
) -> None:
    """Print the road distance in metres of each image point pair, as a JSON list."""
    try:
        cal = load_calibration(calibration)
    except CalibrationError as err:
        _fail(str(err))
    data = _read_json(pairs)
    arr = data.get("pairs") if isinstance(data, dict) else None
    try:
        pr = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError):
        pr = np.empty((0, 0))
    if arr is None or pr.ndim != 2 or pr.shape[1] != 4 or not np.all(np.isfinite(pr)):
        _fail('pairs file must be {"pairs": [[x1, y1, x2, y2], ...]} with finite numbers')
    try:
        dist = road_distance(cal, pr)
    except CalibrationError as err:
        _fail(str(err))
    typer.echo(json.dumps([None if not np.isfinite(d) else float(d) for d in dist]))


for _module in (cmd_synth, cmd_analyze, cmd_evalcmd, cmd_brno, cmd_service_cmds, cmd_worker, cmd_up):
    _module.register(app)


def main() -> None:
    try:
        app()
    except BrokenPipeError:
        sys.exit(0)
