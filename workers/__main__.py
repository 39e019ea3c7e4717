"""``python -m workers [OPTIONS]``: the same as ``crashcast worker [OPTIONS]``."""

from __future__ import annotations

import typer

from crashcast.cmd_worker import worker

if __name__ == "__main__":
    typer.run(worker)
