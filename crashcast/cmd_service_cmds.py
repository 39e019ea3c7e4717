"""Service commands: ``crashcast api`` (``up`` / ``demo`` are added by the lead)."""

from __future__ import annotations

from pathlib import Path

import typer

from service.settings import Settings


def api(
    host: str = typer.Option("127.0.0.1", "--host", help="address to listen on (0.0.0.0 for all interfaces)"),
    port: int = typer.Option(8000, "--port", min=1, max=65535, help="TCP port"),
    redis_url: str = typer.Option(
        None, "--redis-url", help="Redis URL (default CRASHCAST_REDIS_URL; none: start an embedded server)"
    ),
    data_dir: Path = typer.Option(
        None, "--data-dir", help="folder of the embedded Redis's data (default CRASHCAST_DATA_DIR/redis)"
    ),
) -> None:
    """Serve the REST/WebSocket API (FastAPI + uvicorn); docs at /api/v1/docs."""
    from api.app import run_api
    from api.auth import ApiKeyConfigError

    settings = Settings()
    if redis_url:
        settings = settings.model_copy(update={"redis_url": redis_url})
    try:
        run_api(settings, host=host, port=port, data_dir=str(data_dir) if data_dir else None)
    except ApiKeyConfigError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None


def register(app: typer.Typer) -> None:
    """Add this module's commands to `app`."""
    app.command("api")(api)
