"""`crashcast eval`: the paper's tables and crash figures on the synthetic world."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command(name="eval")(eval_command)


def eval_command(
    truth_dir: Path = typer.Argument(..., help="a `crashcast synth` folder, or a suite folder of them"),
    analyze_dir: Path = typer.Argument(..., help="the matching `crashcast analyze` folder (or suite folder)"),
    plots_dir: Path | None = typer.Option(None, "--plots", help="write PNG plots here (default: ANALYZE_DIR)"),
    as_json: bool = typer.Option(False, "--json", help="print the full summary as JSON"),
) -> None:
    """Score analyze output against exact truth: recall, precision, distance, speed, prediction,
    crash detection rate and lead time, false alarms per hour, stopped-vehicle latency."""
    from service.evaluation import markdown_table, plots, scene_pairs, score_scene, summarise
    from service.output_folder import output_folder

    try:
        pairs = scene_pairs(truth_dir, analyze_dir)
        if plots_dir is not None:
            output_folder(plots_dir, "the plots")  # before the scoring, not after it
        scores = [score_scene(t, a) for t, a in pairs]
    except (ValueError, OSError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    summary = summarise(scores)
    written = plots(scores, plots_dir or analyze_dir)
    summary["plots"] = [str(p) for p in written]
    (Path(analyze_dir) / "eval.json").write_text(json.dumps(summary, indent=1))
    typer.echo(json.dumps(summary, indent=1) if as_json else markdown_table(summary))
