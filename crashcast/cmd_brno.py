"""`crashcast eval-brno`: score a BrnoCompSpeed result the way the dataset's evaluator does."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from service.brno import MODES, BrnoFormatError, evaluate, load_ground_truth, load_system_result


def eval_brno(
    gt_data: Path = typer.Argument(..., help="the recording's gt_data.pkl"),
    result: Path = typer.Argument(..., help="system result JSON (BrnoCompSpeed format, or crashcast's system.json)"),
    mode: str = typer.Option(
        "median",
        "--mode",
        help="median: median of speeds over 5-point offsets (the dataset's default); full: first to last "
        "measurement line; reported: the file's own speed_kmh, per car or per frame (last value between the "
        "measurement lines); a crashcast extension",
    ),
    as_json: bool = typer.Option(False, "--json", help="print JSON instead of the tables"),
    details: bool = typer.Option(False, "--details", help="with --json: include every match and measured car"),
) -> None:
    """Speed, recall, false positives and calibration errors of RESULT against GT_DATA."""
    if mode not in MODES:
        typer.echo(f"error: --mode must be one of {', '.join(MODES)}, got {mode!r}", err=True)
        raise typer.Exit(2)
    try:
        gt = load_ground_truth(gt_data)
        res = load_system_result(result)
        ev = evaluate(gt, res, mode)
    except (BrnoFormatError, ValueError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    if as_json:
        payload = {"ground_truth": str(gt_data), "result": str(result)} | ev.to_dict(details=details)
        typer.echo(json.dumps(payload, indent=1))
    else:
        typer.echo(f"{result} vs {gt_data}")
        typer.echo(ev.table())


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app`."""
    app.command("eval-brno")(eval_brno)
