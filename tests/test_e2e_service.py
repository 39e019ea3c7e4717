"""End to end: real Redis, a real uvicorn API, a real worker *process* running the real pipeline on a
rendered synthetic crash, real HTTP / WebSocket clients and a real webhook receiver.

One scene (``rear_end``, the two scripted vehicles only, 960x540, 7 s) is rendered once for the
module; its ``truth.json`` says where and when the crash happens.  One worker process
(``python -m crashcast worker``) serves every camera of the module, as in production: the test only
talks to it through the API and Redis.

(A webhook receiver that is down for a while and gets every alert later is covered with
store-published alerts in ``tests/test_webhooks.py``; it is not repeated here.)
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import redis
from _live_sources import MjpegServer
from _live_sources import W as COUNTER_W
from _svc import ApiServer, WebhookReceiver, start_api, wait_until
from websockets.sync.client import ClientConnection, connect

from service.redis_server import EmbeddedRedis
from service.settings import Settings
from service.store import parse_id
from service.webhooks import verify_signature

REPO = Path(__file__).resolve().parents[1]
CRASH_TYPES = ("crash_detected", "crash_predicted")
# The scripted crash: seed/duration/event time chosen so that it happens 3 s in, ~40 m down the
# road, and the render stays at a few seconds of CPU.  No background traffic, so the crash alert
# is about the two scripted vehicles and nothing else.
SCENE = {"seed": 3, "duration": 7.0, "width": 960, "height": 540, "event_time": 0.55, "traffic": None}
# A crash alert is "about the crash" when it is this close to the truth contact point.  A
# ``crash_predicted`` alert is raised before the contact, located between the two vehicles as
# they are then: at ~70 km/h closing on a braking leader, up to ~10 m short of the contact point.
NEAR_M = 10.0
LOCATION = {"lat": 49.19, "lon": 16.61, "road": "D1 km 190", "direction": "Praha"}
SECRET = "e2e-shared-secret-0123456789"


# ---- fixtures (module scope: one render, one Redis content, one API, one worker) ------------


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from service.synth.render import render_scene
    from service.synth.scenes import make_scene

    out = tmp_path_factory.mktemp("e2e-scene")
    render_scene(make_scene("rear_end", **SCENE), out, progress=False)
    truth = json.loads((out / "truth.json").read_text())
    assert truth["collisions"], "the rear_end scene must contain a collision"
    cal = json.loads((out / "calibration.json").read_text())
    return {
        "video": out / "video.mp4",
        "truth": truth,
        "collision": truth["collisions"][0],
        "calibration": {k: cal[k] for k in ("vp1", "vp2", "pp", "scale")},
        "n_frames": int(truth["n_frames"]),
    }


@pytest.fixture(scope="module")
def e2e_api(redis_server: EmbeddedRedis) -> Iterator[ApiServer]:
    redis_server.start()
    client = redis.Redis.from_url(redis_server.url)
    client.flushall()  # the module's own Redis content (the function-scoped fixtures are not used here)
    client.close()
    settings = Settings(
        redis_url=redis_server.url,
        webhook_allowlist="127.0.0.1",
        ws_heartbeat_s=0.5,
        webhook_retry_base_s=0.2,
        webhook_retry_max_s=1.0,
    )
    srv = start_api(settings)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def worker(e2e_api: ApiServer, redis_server: EmbeddedRedis, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """``crashcast worker`` as its own process, found through CRASHCAST_REDIS_URL, the real pipeline."""
    log_path = tmp_path_factory.mktemp("e2e-worker") / "worker.log"
    env = dict(os.environ, CRASHCAST_REDIS_URL=redis_server.url, CRASHCAST_LOG_LEVEL="info")
    env.pop("CRASHCAST_DETECTOR", None)  # the default (motion) detector: no model file needed
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "crashcast", "worker", "--id", "e2e-worker", "--lease-ttl", "2",
             "--stall-timeout", "2", "--reconnect-max", "0.5", "--cv-threads", "1"],
            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    proc.log_path = log_path  # type: ignore[attr-defined]
    yield proc
    proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"worker did not stop on SIGTERM; log:\n{log_path.read_text()[-3000:]}") from None
    assert rc == 0, f"worker exited with {rc}; log:\n{log_path.read_text()[-3000:]}"


@pytest.fixture(scope="module")
def receiver() -> Iterator[WebhookReceiver]:
    r = WebhookReceiver().start()
    yield r
    r.stop()


@pytest.fixture(scope="module")
def crash_camera(
    e2e_api: ApiServer, worker: Any, scene: dict[str, Any], receiver: WebhookReceiver
) -> Iterator[dict[str, Any]]:
    """The webhook and a dashboard WebSocket are set up, *then* the crash camera is added (looping file)."""
    api = e2e_api.api
    r = httpx.post(f"{api}/webhooks", json={"url": receiver.url, "secret": SECRET, "types": list(CRASH_TYPES)})
    assert r.status_code == 201, r.text
    with connect(f"{e2e_api.ws_url}/api/v1/ws/alerts?cameras=crash", open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        body = {
            "source": f"file://{scene['video']}?realtime=0&loop=1",
            "name": "D1 Gate 4 (synthetic)",
            "location": LOCATION,
            "calibration": scene["calibration"],
            "speed_limit_kmh": 130,
        }
        r = httpx.put(f"{api}/cameras/crash", json=body)
        assert r.status_code == 201, r.text
        yield {"ws": ws}


# ---- helpers -------------------------------------------------------------------------------


def distance_to_crash(alert: dict[str, Any], collision: dict[str, Any]) -> float:
    (x, y), (cx, cy) = alert["location_m"], collision["location_m"]
    return math.hypot(x - cx, y - cy)


def is_the_crash(alert: dict[str, Any], collision: dict[str, Any], n_frames: int) -> bool:
    """A crash alert located at the truth crash, raised around its time in the (looping) video."""
    if alert["type"] not in CRASH_TYPES or distance_to_crash(alert, collision) > NEAR_M:
        return False
    dt = (alert["frame"] % n_frames - collision["frame"]) / 25.0
    # crash_detected waits for the impact signature (a speed loss kept for impact_sustain_s).
    return -2.5 <= dt <= (4.0 if alert["type"] == "crash_detected" else 2.0)


def recv_alert(ws: ClientConnection, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no alert")
        msg = json.loads(ws.recv(timeout=left))
        if msg["type"] == "alert":
            return msg
        assert msg["type"] == "heartbeat", msg


def worker_log(worker: Any) -> str:
    return Path(worker.log_path).read_text()[-4000:]


# ---- the tests -----------------------------------------------------------------------------


def test_a_crash_reaches_a_websocket_client_and_a_signed_webhook(
    e2e_api: ApiServer, worker: Any, scene: dict[str, Any], crash_camera: dict[str, Any], receiver: WebhookReceiver
) -> None:
    collision = scene["collision"]
    ws: ClientConnection = crash_camera["ws"]
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + 45
    hit = None
    while hit is None:
        try:
            msg = recv_alert(ws, max(0.1, deadline - time.monotonic()))
        except TimeoutError:
            raise AssertionError(
                f"no crash alert near {collision['location_m']} (frame {collision['frame']}) within 45 s; "
                f"got {[(m['alert']['type'], m['alert']['location_m'], m['alert']['frame']) for m in seen]}\n"
                f"worker log:\n{worker_log(worker)}"
            ) from None
        seen.append(msg)
        if is_the_crash(msg["alert"], collision, scene["n_frames"]):
            hit = msg
    alert = hit["alert"]
    print(
        f"\ncrash alert {alert['type']} at {alert['location_m']} frame {alert['frame']} "
        f"({distance_to_crash(alert, collision):.1f} m from the truth contact at {collision['location_m']})"
    )
    # Where to send help: the camera's name and location ride on the alert itself.
    assert alert["camera"] == "crash" and alert["camera_name"] == "D1 Gate 4 (synthetic)"
    assert alert["camera_location"] == LOCATION
    assert len(alert["vehicles"]) == 2
    # The alert is in Redis (REST) under the same stream id the WebSocket gave.
    listed = httpx.get(f"{e2e_api.api}/alerts", params={"camera": "crash", "limit": 500}).json()["alerts"]
    assert hit["stream_id"] in {a["stream_id"] for a in listed}

    # The same alert reaches the webhook, signed with the subscriber's secret.
    def delivered() -> dict[str, Any] | None:
        for rec in list(receiver.received):
            if rec.json()["stream_id"] == hit["stream_id"]:
                return {"headers": rec.headers, "body": rec.body}
        return None

    got = wait_until(delivered, 15, "the webhook delivery of the crash alert")
    h, body = got["headers"], got["body"]
    assert verify_signature(SECRET, body, h["x-crashcast-timestamp"], h["x-crashcast-signature"])
    assert not verify_signature("another-secret-of-16+", body, h["x-crashcast-timestamp"], h["x-crashcast-signature"])
    assert not verify_signature(SECRET, body + b" ", h["x-crashcast-timestamp"], h["x-crashcast-signature"])
    payload = json.loads(body)
    assert payload["alert"]["id"] == alert["id"] and payload["alert"]["camera_location"] == LOCATION
    assert h["idempotency-key"] == f"{alert['id']}:{alert['update']}"
    # Only the subscribed types were delivered.
    assert {r.json()["alert"]["type"] for r in list(receiver.received)} <= set(CRASH_TYPES)


def test_a_dashboard_that_disconnects_and_resumes_gets_every_missed_worker_alert_once(
    e2e_api: ApiServer, crash_camera: dict[str, Any]
) -> None:
    ws: ClientConnection = crash_camera["ws"]
    last_id = recv_alert(ws, 40)["stream_id"]  # a live alert from the worker (the video loops)
    ws.close()  # the dashboard goes away ...

    def missed() -> list[dict[str, Any]]:
        page = httpx.get(f"{e2e_api.api}/alerts", params={"camera": "crash", "since": last_id, "limit": 500}).json()
        return [a for a in page["alerts"] if a["stream_id"] != last_id]

    # ... while the worker raises more alerts (at least two), then it comes back with last_id.
    wait_until(lambda: len(missed()) >= 2, 60, "two more worker alerts while the dashboard is away", step=0.2)
    with connect(f"{e2e_api.ws_url}/api/v1/ws/alerts?cameras=crash&last_id={last_id}", open_timeout=10) as ws2:
        assert json.loads(ws2.recv(timeout=10))["type"] == "hello"
        expected = [a["stream_id"] for a in missed()]
        got: list[str] = []
        while len(got) < len(expected):
            got.append(recv_alert(ws2, 10)["stream_id"])
        assert got == expected  # every missed alert, in order, once
        # Anything after is new (later than the last missed one), never a repeat.
        try:
            nxt = recv_alert(ws2, 1.0)["stream_id"]
        except TimeoutError:
            nxt = None
        if nxt is not None:
            assert parse_id(nxt) > parse_id(expected[-1])


def test_a_calibration_uploaded_while_the_worker_runs_changes_the_reported_speeds(
    e2e_api: ApiServer, scene: dict[str, Any], crash_camera: dict[str, Any]
) -> None:
    """Every frame's state (``/ws/cameras/crash`` from ``last_id=0``), before and after the upload, compared
    at the same moment of the looping video: with the scale doubled, the reported speeds double."""
    api, n = e2e_api.api, scene["n_frames"]
    cal2 = dict(scene["calibration"], scale=2 * scene["calibration"]["scale"])
    before: dict[tuple[int, int], float] = {}
    after: dict[tuple[int, int], float] = {}
    put_at: float | None = None
    applied_loop: int | None = None

    def ratios() -> list[float]:
        return [after[f] / before[f] for f in sorted(set(before) & set(after)) if before[f] > 10.0]

    with connect(f"{e2e_api.ws_url}/api/v1/ws/cameras/crash?last_id=0", open_timeout=10, max_size=None) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        deadline = time.monotonic() + 90
        while len(ratios()) < 25:
            assert time.monotonic() < deadline, f"too few comparable frames: {len(before)} before, {len(after)} after"
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] != "state":
                continue
            st = msg["state"]
            # Upload once a whole loop of the video has been seen, and the replay has caught up with live.
            if put_at is None and st["frame"] >= n + 10 and st["captured_at"] > time.time() - 1.0:
                r = httpx.put(f"{api}/cameras/crash/calibration", json=cal2)
                assert r.status_code == 200, r.text
                assert r.json()["calibration"]["scale"] == pytest.approx(cal2["scale"])
                put_at = time.time()
            if not st["vehicles"]:
                continue
            # The same moment of two loops, with as many vehicles: their summed speeds compare, whichever
            # track ids they got this time round.
            # Each loop of the file starts a fresh pipeline at frame 0, but the upload rebuilds it mid-loop
            # (a fresh background model and fresh tracks there): "after" frames come only from loops that
            # began once the new calibration was surely applied, so both sides start the same way.
            speed, f = sum(v["speed_kmh"] for v in st["vehicles"]), (st["frame"] % n, len(st["vehicles"]))
            loop = st["frame"] // n
            if put_at is None or st["captured_at"] < put_at - 0.2:
                before[f] = speed
            elif st["captured_at"] > put_at + 1.0:  # the worker polls the version a few times a second
                if applied_loop is None:
                    applied_loop = loop
                elif loop > applied_loop:
                    after[f] = speed
    print(f"\nspeed ratio after/before the doubled scale: median {np.median(ratios()):.3f} over {len(ratios())} frames")
    assert float(np.median(ratios())) == pytest.approx(2.0, rel=0.1), ratios()


def test_an_http_camera_that_goes_away_comes_back_by_reconnecting(
    e2e_api: ApiServer, worker: Any, scene: dict[str, Any]
) -> None:
    api = e2e_api.api
    cam = MjpegServer(fps=10).start()
    # The camera's small frames (64x48) get the scene's calibration scaled to them: the worker refuses
    # frames a calibration was not made for (a principal point outside them).
    s = COUNTER_W / SCENE["width"]
    cal = {k: [v * s for v in scene["calibration"][k]] for k in ("vp1", "vp2", "pp")}
    cal["scale"] = scene["calibration"]["scale"]
    try:
        body = {"source": cam.url, "name": "HTTP cam", "location": LOCATION, "calibration": cal}
        assert httpx.put(f"{api}/cameras/http-cam", json=body).status_code == 201

        def status() -> dict[str, Any]:
            return httpx.get(f"{api}/cameras/http-cam/status").json()

        def frames_of(s: dict[str, Any]) -> int:
            return int(s.get("frames") or 0)

        online = wait_until(lambda: (s := status())["online"] and frames_of(s) > 3 and s, 30, "the camera online")
        assert online["worker"] == "e2e-worker"
        connections = cam.connections
        cam.stop()  # the camera goes away (connections cut, port closed)
        down = wait_until(lambda: not (s := status())["online"] and s, 15, "the camera reported offline")
        assert down["error"], down
        cam.start()  # it comes back on the same port
        back = wait_until(
            lambda: (s := status())["online"] and frames_of(s) > frames_of(down) and s, 30, "the camera back online"
        )
        assert cam.connections > connections  # by reconnecting
        assert back["error"] is None
    finally:
        cam.stop()
        httpx.delete(f"{api}/cameras/http-cam")
