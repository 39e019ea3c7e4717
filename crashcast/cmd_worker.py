"""``crashcast worker``: the ingest worker (``workers.worker.run_worker``)."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from service.settings import Settings
from workers.sources import SourceOptions
from workers.worker import WorkerOptions, default_worker_id, load_factory, run_worker


def worker(
    redis_url: str = typer.Option(
        None, "--redis-url", help="Redis URL (default CRASHCAST_REDIS_URL; none: start an embedded server)"
    ),
    data_dir: Path = typer.Option(None, "--data-dir", help="folder of the embedded Redis (default CRASHCAST_DATA_DIR)"),
    worker_id: str = typer.Option(None, "--id", help="worker id (default host-pid-random)"),
    lease_ttl: float = typer.Option(10.0, "--lease-ttl", min=0.3, help="seconds a camera lease lasts (renewed at 1/3)"),
    max_cameras: int = typer.Option(None, "--max-cameras", min=0, help="serve at most this many cameras"),
    fast: bool = typer.Option(False, "--fast", help="play files as fast as possible (default: at their frame rate)"),
    loop: bool = typer.Option(False, "--loop", help="loop file sources"),
    stall_timeout: float = typer.Option(5.0, "--stall-timeout", min=0.1, help="reconnect a silent stream after s"),
    open_timeout: float = typer.Option(5.0, "--open-timeout", min=0.1, help="give up opening a stream after s"),
    reconnect_max: float = typer.Option(10.0, "--reconnect-max", min=0.1, help="cap of the reconnect back-off, s"),
    jpeg_fps: float = typer.Option(5.0, "--jpeg-fps", min=0.0, help="annotated JPEGs per second per camera"),
    decode_threads: int = typer.Option(0, "--decode-threads", min=0, help="FFmpeg decoder threads (0: default)"),
    cv_threads: int = typer.Option(
        None, "--cv-threads", min=0, help="OpenCV threads per call (default: one per core; 1 suits many cameras)"
    ),
    pipeline: str = typer.Option(
        "workers.pipeline_factory:default_pipeline_factory",
        "--pipeline",
        help="pipeline factory 'module:callable' taking a CameraConfig, returning a processor",
    ),
    log_level: str = typer.Option(
        None, "--log-level", help="debug, info, warning, error (default CRASHCAST_LOG_LEVEL)"
    ),
) -> None:
    """Serve cameras: claim them through leases in Redis, read their streams, run the pipeline, publish."""
    settings = Settings()
    updates = {k: v for k, v in {"redis_url": redis_url, "data_dir": data_dir, "log_level": log_level}.items() if v}
    if updates:
        settings = settings.model_copy(update=updates)
    logging.basicConfig(
        level=getattr(logging, str(settings.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        factory = load_factory(pipeline)
        options = WorkerOptions(
            worker_id=worker_id or default_worker_id(),
            lease_ttl_s=lease_ttl,
            max_cameras=max_cameras,
            jpeg_max_fps=jpeg_fps,
            cv_threads=cv_threads,
            source=SourceOptions(
                realtime=not fast,
                loop=loop,
                stall_timeout_s=stall_timeout,
                open_timeout_s=open_timeout,
                backoff_max_s=reconnect_max,
                decode_threads=decode_threads,
            ),
        )
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    w = run_worker(settings, factory=factory, options=options)
    typer.echo(f"worker {w.worker_id} stopped", err=True)


def register(app: typer.Typer) -> None:
    """Add ``worker`` to `app`."""
    app.command("worker")(worker)
