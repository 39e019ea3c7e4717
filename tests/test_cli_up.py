"""``crashcast up`` and ``crashcast demo`` as real subprocesses: embedded Redis, API and worker in one
command, cameras from a YAML file, clean exit on SIGTERM (nothing left running), bad YAML refused."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from _live_sources import free_port
from _svc import wait_until

from crashcast.cmd_up import DEMO_SCENE, DEMO_SPEC_FILE, CamerasFileError, demo_scene_cached, load_cameras_file

REPO = Path(__file__).resolve().parents[1]
LOCATION = {"lat": 49.2, "lon": 16.6, "road": "D1 km 194", "direction": "north"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short, small synthetic scene with traffic (rendered once for the module)."""
    from service.synth.render import render_scene
    from service.synth.scenes import make_scene

    out = tmp_path_factory.mktemp("cli-scene")
    render_scene(make_scene("rear_end", seed=3, duration=5.0, width=640, height=360), out, progress=False)
    return out


def pid_alive(pid: int) -> bool:
    """True for a running process (a zombie, already dead, counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def redis_pid(data_dir: Path) -> int:
    info = json.loads((data_dir / "redis" / "redis.json").read_text())
    return int(info["pid"])


class Served:
    """One ``crashcast up``/``demo`` process and what it started."""

    def __init__(self, args: list[str], data_dir: Path, port: int) -> None:
        self.data_dir, self.port = data_dir, port
        self.base = f"http://127.0.0.1:{port}"
        self.api = self.base + "/api/v1"
        env = {k: v for k, v in os.environ.items() if k not in ("CRASHCAST_REDIS_URL", "CRASHCAST_API_KEYS")}
        env["CRASHCAST_LOG_LEVEL"] = "warning"
        self.log = data_dir.parent / f"{data_dir.name}.log"
        with self.log.open("wb") as fh:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "crashcast", *args, "--port", str(port), "--data-dir", str(data_dir)],
                cwd=REPO, env=env, stdout=fh, stderr=subprocess.STDOUT,
            )  # fmt: skip

    def output(self) -> str:
        return self.log.read_text()

    def get(self, path: str) -> httpx.Response:
        if self.proc.poll() is not None:
            raise AssertionError(f"crashcast exited with {self.proc.returncode}:\n{self.output()[-3000:]}")
        return httpx.get(self.api + path, timeout=5)

    def worker_pid(self) -> int:
        line = next(ln for ln in self.output().splitlines() if ln.startswith("worker pid "))
        return int(line.split()[2].rstrip(";"))

    def terminate(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"crashcast did not stop on SIGTERM:\n{self.output()[-3000:]}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Any]:
    started: list[Served] = []

    def factory(*args: str, data_dir: Path | None = None) -> Served:
        s = Served(list(args), data_dir or tmp_path / "data", free_port())
        started.append(s)
        return s

    yield factory
    for s in started:
        s.kill()


def see_camera_working(s: Served, cam: str, name: str) -> dict[str, Any]:
    """/readyz, then the camera in the list, online, and live vehicles on the road."""
    wait_until(lambda: s.get("/healthz") and httpx.get(s.base + "/readyz", timeout=2).status_code == 200, 60, "/readyz")
    wait_until(lambda: s.get(f"/cameras/{cam}").status_code == 200, 20, f"camera {cam}")
    assert s.get(f"/cameras/{cam}").json()["config"]["name"] == name
    status = wait_until(lambda: (st := s.get(f"/cameras/{cam}/status").json())["online"] and st, 60, "camera online")

    def vehicles() -> list[dict[str, Any]]:
        r = s.get(f"/cameras/{cam}/vehicles")
        return r.json()["vehicles"] if r.status_code == 200 else []

    seen = wait_until(vehicles, 60, "vehicles reported by the worker", step=0.1)
    assert all(v["speed_kmh"] >= 0 and len(v["footprint_m"]) == 4 for v in seen)
    return status


def assert_all_stopped(s: Served, rc: int, worker: int, redis: int) -> None:
    assert rc == 0, f"exit code {rc}:\n{s.output()[-3000:]}"
    assert not pid_alive(worker), "the worker process was left running"
    assert not pid_alive(redis), "the embedded redis-server was left running"
    assert not (s.data_dir / "redis" / "redis.json").exists()  # the server's marker is removed with it
    with pytest.raises(httpx.TransportError):
        httpx.get(s.base + "/healthz", timeout=2)


def test_up_serves_cameras_from_yaml_and_stops_cleanly_on_sigterm(serve: Any, scene: Path, tmp_path: Path) -> None:
    cams = tmp_path / "site"
    cams.mkdir()
    shutil.copy(scene / "video.mp4", cams / "gate.mp4")
    shutil.copy(scene / "calibration.json", cams / "gate.calibration.json")
    (cams / "cameras.yaml").write_text(
        "cameras:\n"
        "  - id: gate-4\n"
        "    name: Gate 4\n"
        "    source: gate.mp4?loop=1\n"  # relative to the YAML file
        "    calibration: gate.calibration.json\n"  # a file path, not inline
        f"    location: {json.dumps(LOCATION)}\n"
        "    speed_limit_kmh: 110\n"
    )
    s = serve("up", "--cameras", str(cams / "cameras.yaml"))
    status = see_camera_working(s, "gate-4", "Gate 4")
    assert status["worker"] and status["fps"] >= 0
    cfg = s.get("/cameras/gate-4").json()["config"]
    assert cfg["location"] == LOCATION and cfg["calibration"]["scale"] > 0
    rpid = redis_pid(s.data_dir)  # read while it runs: the marker goes with the server
    rc = s.terminate()
    assert_all_stopped(s, rc, s.worker_pid(), rpid)


def test_demo_serves_the_cached_demo_scene(serve: Any, scene: Path, tmp_path: Path) -> None:
    data = tmp_path / "demo-data"
    shutil.copytree(scene, data / "demo-scene")  # the cached render: the command skips rendering
    (data / "demo-scene" / DEMO_SPEC_FILE).write_text(json.dumps(DEMO_SCENE))
    s = serve("demo", data_dir=data)
    see_camera_working(s, "demo", "Demo motorway, synthetic")
    assert "rendering" not in s.output()
    rpid = redis_pid(s.data_dir)  # read while it runs: the marker goes with the server
    rc = s.terminate()
    assert_all_stopped(s, rc, s.worker_pid(), rpid)


def test_a_cached_demo_scene_of_another_spec_is_rendered_anew(tmp_path: Path) -> None:
    d = tmp_path / "demo-scene"
    assert not demo_scene_cached(d)  # nothing there
    d.mkdir()
    (d / "video.mp4").write_bytes(b"\0")
    assert not demo_scene_cached(d)  # a render of an older demo, before the spec was kept
    (d / DEMO_SPEC_FILE).write_text(json.dumps({**DEMO_SCENE, "camera": "another"}))
    assert not demo_scene_cached(d)
    (d / DEMO_SPEC_FILE).write_text("{not json")
    assert not demo_scene_cached(d)
    (d / DEMO_SPEC_FILE).write_text(json.dumps(DEMO_SCENE))
    assert demo_scene_cached(d)


def test_bad_cameras_yaml_exits_2_with_a_clear_message(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("cameras:\n  - id: a\n    source: [unclosed\n")
    env = {k: v for k, v in os.environ.items() if k != "CRASHCAST_REDIS_URL"}
    r = subprocess.run(
        [sys.executable, "-m", "crashcast", "up", "--cameras", str(bad), "--port", str(free_port()),
         "--data-dir", str(tmp_path / "d")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert "not valid YAML" in r.stderr and str(bad) in r.stderr
    assert not (tmp_path / "d" / "redis" / "redis.json").exists()  # refused before anything started


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("cameras: 3\n", "expected 'cameras:'"),
        ("cameras:\n  - name: no id\n    source: a.mp4\n", "camera #1 needs an 'id'"),
        ("cameras:\n  - id: c\n    source: a.mp4\n    calibration: missing.json\n", "cannot load calibration"),
        ("cameras:\n  - id: c\n    source: a.mp4\n    speed_limit_kmh: fast\n", "camera 'c': speed_limit_kmh"),
    ],
)
def test_load_cameras_file_says_what_is_wrong(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "cameras.yaml"
    path.write_text(text)
    with pytest.raises(CamerasFileError, match=expected):
        load_cameras_file(path)


def test_load_cameras_file_resolves_paths_relative_to_the_yaml(scene: Path, tmp_path: Path) -> None:
    shutil.copy(scene / "calibration.json", tmp_path / "cal.json")
    path = tmp_path / "cams.yaml"
    path.write_text("cameras:\n  x:\n    source: v.mp4?loop=1\n    calibration: cal.json\n")
    cams = load_cameras_file(path)
    assert list(cams) == ["x"]
    assert cams["x"].source == f"file://{tmp_path / 'v.mp4'}?loop=1"
    want = json.loads((scene / "calibration.json").read_text())
    assert cams["x"].calibration_obj().scale == pytest.approx(want["scale"])
