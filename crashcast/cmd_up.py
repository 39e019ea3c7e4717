"""`crashcast up` (Redis + API + a worker on one machine) and `crashcast demo`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import typer

from service.settings import Settings


def register(app: typer.Typer) -> None:
    app.command()(up)
    app.command()(demo)


class CamerasFileError(ValueError):
    """A cameras YAML file that cannot be used; the message says where and why."""


def load_cameras_file(path: Path) -> dict[str, Any]:
    """``{camera_id: CameraConfig}`` from YAML: ``cameras:`` as a list of ``{id, ...}`` or a mapping.

    Each entry is in the ``PUT /cameras/{id}`` form; ``calibration`` may be inline or the path
    of a calibration JSON file, and relative paths (calibration, file sources) are taken
    relative to the YAML file.
    """
    import yaml
    from pydantic import ValidationError

    from service.camera_config import CameraConfig

    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as err:
        raise CamerasFileError(f"cannot read {path}: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise CamerasFileError(f"{path} is not valid YAML: {err}") from None
    entries = doc.get("cameras") if isinstance(doc, dict) else doc
    if isinstance(entries, dict):
        entries = [{"id": k, **(v or {})} for k, v in entries.items()]
    if not isinstance(entries, list) or not entries:
        raise CamerasFileError(f"{path}: expected 'cameras:' with a list of cameras (each with an 'id') or a mapping")
    out: dict[str, Any] = {}
    base = path.parent
    for n, raw in enumerate(entries):
        if not isinstance(raw, dict) or "id" not in raw:
            raise CamerasFileError(f"{path}: camera #{n + 1} needs an 'id'")
        entry = dict(raw)
        cam_id = str(entry.pop("id"))
        cal = entry.get("calibration")
        if isinstance(cal, str):
            cal_path = (base / cal) if not Path(cal).is_absolute() else Path(cal)
            try:
                entry["calibration"] = json.loads(cal_path.read_text())
            except (OSError, json.JSONDecodeError) as err:
                msg = f"{path}: camera {cam_id!r}: cannot load calibration {cal_path}: {err}"
                raise CamerasFileError(msg) from None
        src = entry.get("source")
        if isinstance(src, str) and "://" not in src:
            p, _, query = src.partition("?")
            full = Path(p) if Path(p).is_absolute() else (base / p).resolve()
            # Options such as ?loop=1 are only parsed from file:// URLs.
            entry["source"] = f"file://{full}?{query}" if query else str(full)
        try:
            out[cam_id] = CameraConfig.model_validate(entry)
        except ValidationError as err:
            msgs = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in err.errors())
            raise CamerasFileError(f"{path}: camera {cam_id!r}: {msgs}") from None
    return out


def _serve(settings: Settings, cameras: dict[str, Any], host: str, port: int, data_dir: Path) -> None:
    import redis

    from api.app import run_api
    from service.redis_server import redis_for
    from service.store import Store

    with redis_for(settings, data_dir / "redis") as url:
        store = Store.from_settings(redis.Redis.from_url(url), settings)
        for cam_id, cfg in cameras.items():
            version = store.put_camera(cam_id, cfg)
            typer.echo(f"camera {cam_id}: {cfg.name or cfg.source} (config version {version})")
        env = {**os.environ, "CRASHCAST_REDIS_URL": url}
        worker = subprocess.Popen([sys.executable, "-m", "crashcast", "worker"], env=env)
        typer.echo(f"worker pid {worker.pid}; API on http://{host}:{port}/ (docs /api/v1/docs)")
        try:
            run_api(settings.model_copy(update={"redis_url": url}), host=host, port=port)
        except SystemExit as stop:
            # run_api turns SIGTERM into SystemExit(128 + 15) once uvicorn has shut down: for `up` that
            # is the requested, clean shutdown (exit 0, as the worker), not a failure.
            if stop.code != 128 + signal.SIGTERM:
                raise
        finally:
            worker.send_signal(signal.SIGTERM)
            try:
                worker.wait(timeout=15)
            except subprocess.TimeoutExpired:
                worker.kill()


def up(
    cameras: Path | None = typer.Option(None, "--cameras", help="cameras YAML (PUT /cameras/{id} form)"),
    port: int = typer.Option(8000, "--port", min=1, max=65535),
    host: str = typer.Option("127.0.0.1", "--host"),
    data_dir: Path = typer.Option(Path("crashcast-data"), "--data-dir", help="embedded Redis data and logs"),
) -> None:
    """Everything on one machine: embedded Redis (unless CRASHCAST_REDIS_URL), the API and a worker."""
    cams: dict[str, Any] = {}
    if cameras is not None:
        try:
            cams = load_cameras_file(cameras)
        except CamerasFileError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(2) from None
    _serve(Settings(), cams, host, port, data_dir)


# A rear-end crash seen from a bridge looking back along the road (the suite's `bridge_tele` camera):
# crashcast warns of it 0.5 s before contact and reports it 2.3 s after.  (From the preset's own low
# camera the car that hits hides the van it hits, and neither is seen: see README, Known limits.)
DEMO_SCENE = {"scene": "rear_end", "seed": 11, "duration": 24.0, "width": 1280, "height": 720, "camera": "bridge_tele"}
DEMO_SPEC_FILE = "demo-spec.json"  # what the cached render was made from: another spec renders anew


def demo_scene_cached(scene_dir: Path) -> bool:
    """Whether ``scene_dir`` holds a render of today's `DEMO_SCENE` (an older demo's is rendered anew)."""
    try:
        return (scene_dir / "video.mp4").exists() and json.loads((scene_dir / DEMO_SPEC_FILE).read_text()) == DEMO_SCENE
    except (OSError, ValueError):
        return False


def demo(
    port: int = typer.Option(8000, "--port", min=1, max=65535),
    host: str = typer.Option("127.0.0.1", "--host"),
    data_dir: Path = typer.Option(Path("crashcast-data"), "--data-dir"),
) -> None:
    """Render a synthetic scene with a crash (once; cached in DATA_DIR) and run `up` on it, looping."""
    from service.synth.render import render_scene
    from service.synth.scenes import make_scene
    from service.synth.suite import CAMERAS

    scene_dir = data_dir / "demo-scene"
    if not demo_scene_cached(scene_dir):
        typer.echo(f"rendering the demo scene into {scene_dir} (once) ...")
        spec = dict(DEMO_SCENE)
        name, camera = spec.pop("scene"), spec.pop("camera")
        render_scene(make_scene(name, camera=CAMERAS[camera], **spec), scene_dir, progress=True)
        (scene_dir / DEMO_SPEC_FILE).write_text(json.dumps(DEMO_SCENE))
    cams_yaml = data_dir / "demo-cameras.yaml"
    cams_yaml.write_text(
        "cameras:\n"
        "  - id: demo\n"
        "    name: Demo motorway, synthetic\n"
        "    source: demo-scene/video.mp4?loop=1\n"
        "    calibration: demo-scene/lines.json\n"
        "    location: {lat: 49.2, lon: 16.6, road: D1 km 194, direction: north}\n"
        "    speed_limit_kmh: 130\n"
    )
    cams = load_cameras_file(cams_yaml)
    _serve(Settings(), cams, host, port, data_dir)
