"""The REST API, served by a real uvicorn on 127.0.0.1, over a real Redis, with a real HTTP client."""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import redis
from _svc import ApiServer, wait_until

from service.calibration import Calibration
from service.geometry import road_to_image
from service.schemas import Alert, FrameState, VehicleState
from service.store import Store

VP = {"vp1": [700.0, -200.0], "vp2": [-3000.0, 400.0], "pp": [640.0, 360.0], "scale": 0.05}
CAL = Calibration(np.array(VP["vp1"]), np.array(VP["vp2"]), np.array(VP["pp"]), VP["scale"])
CAMERA = {
    "source": "rtsp://127.0.0.1:8554/gate4",
    "name": "Gate 4",
    "location": {"lat": 49.19, "lon": 16.61, "road": "D1 km 190", "direction": "Praha"},
    "calibration": VP,
    "roi": [[0, 300], [1280, 300], [1280, 720], [0, 720]],
    "speed_limit_kmh": 130,
    "thresholds": {"ttc_s": 1.2},
}
KEYS = "viewer:view-key-1,operator:oper-key-2,admin:admin-key-3"


def hdr(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
def client(api: ApiServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=api.api, timeout=10) as c:
        yield c


def line_groups(cal: Calibration) -> dict[str, Any]:
    """Segments of two road lines along the traffic and two across it, and one 7 m reference, projected exactly."""

    def seg(a: tuple[float, float], b: tuple[float, float]) -> list[float]:
        p = road_to_image(cal, np.array([a, b], dtype=np.float64))
        assert np.all(np.isfinite(p))
        return [float(v) for v in p.ravel()]

    ref = road_to_image(cal, np.array([[3.0, 0.0], [10.0, 0.0]]))
    return {
        "lines_u": [seg((2, -3), (12, -3)), seg((2, 3), (12, 3))],
        "lines_v": [seg((3, -6), (3, 6)), seg((10, -6), (10, 6))],
        "reference": {"points": ref.tolist(), "distance_m": 7.0},
    }


def jpeg(w: int, h: int) -> bytes:
    img = np.full((h, w, 3), 90, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def snapshot(c: httpx.Client, cam: str) -> tuple[int, Any]:
    r = c.get(f"/cameras/{cam}")
    return r.status_code, r.json()


# ---------------------------------------------------------------- cameras


def test_camera_crud(client: httpx.Client) -> None:
    assert client.get("/cameras").json() == {"cameras": []}
    r = client.put("/cameras/gate-4", json=CAMERA)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["id"] == "gate-4" and body["version"] == 1
    assert body["config"]["calibration"]["focal"] == pytest.approx(CAL.focal, rel=1e-12)
    r = client.put("/cameras/gate-4", json={**CAMERA, "name": "Gate 4 (north)"})
    assert r.status_code == 200 and r.json()["version"] == 2
    got = client.get("/cameras/gate-4").json()
    assert got["config"]["name"] == "Gate 4 (north)" and got["config"]["location"]["road"] == "D1 km 190"
    assert [c["id"] for c in client.get("/cameras").json()["cameras"]] == ["gate-4"]
    st = client.get("/cameras/gate-4/status").json()
    assert st["online"] is False and st["camera"] == "gate-4" and st["lease_owner"] is None
    assert client.delete("/cameras/gate-4").status_code == 204
    assert client.get("/cameras/gate-4").status_code == 404
    assert client.delete("/cameras/gate-4").status_code == 404
    assert client.get("/cameras").json() == {"cameras": []}


def test_status_reports_what_the_worker_wrote(client: httpx.Client, store: Store) -> None:
    import time

    from service.camera_config import CameraStatus

    client.put("/cameras/c1", json=CAMERA)
    store.put_status("c1", CameraStatus(online=True, fps=24.5, frames=100, dropped_frames=4, last_frame_at=time.time()))
    store.claim_camera("c1", "worker-a", 5000)
    st = client.get("/cameras/c1/status").json()
    assert (st["online"], st["fps"], st["frames"], st["dropped_frames"], st["lease_owner"]) == (
        True,
        24.5,
        100,
        4,
        "worker-a",
    )


# ---------------------------------------------------------------- calibration


def test_calibration_upload_vanishing_points(client: httpx.Client) -> None:
    client.put("/cameras/c1", json={**CAMERA, "calibration": None})
    r = client.put("/cameras/c1/calibration", params={"preview": "base64"}, json=VP)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["calibration"]["focal"] == pytest.approx(CAL.focal, rel=1e-12)
    assert body["version"] == 2
    png = base64.b64decode(body["preview_png_base64"])
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (720, 1280, 3)  # no frame yet: black frame of the calibration's size (2 * pp)
    assert img.max() > 0  # the grid is drawn
    r = client.get(body["preview_png_url"].removeprefix("/api/v1"))
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert client.get("/cameras/c1").json()["config"]["calibration"]["vp2"] == VP["vp2"]


def test_calibration_upload_line_groups_uses_frame_centre(client: httpx.Client, store: Store) -> None:
    client.put("/cameras/c1", json={**CAMERA, "calibration": None})
    store.put_frame_jpeg("c1", jpeg(1280, 720))  # the principal point defaults to this frame's centre
    r = client.put("/cameras/c1/calibration", json=line_groups(CAL))
    assert r.status_code == 200, r.text
    cal = r.json()["calibration"]
    assert cal["pp"] == [640.0, 360.0]
    np.testing.assert_allclose(cal["vp1"], VP["vp1"], rtol=1e-6)
    np.testing.assert_allclose(cal["vp2"], VP["vp2"], rtol=1e-6)
    assert cal["scale"] == pytest.approx(VP["scale"], rel=1e-6)
    assert cal["focal"] == pytest.approx(CAL.focal, rel=1e-6)
    png = client.get("/cameras/c1/calibration/preview.png").content
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape == (720, 1280, 3)


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        ({"vp1": [700, -200], "vp2": [3000, 400], "pp": [640, 360]}, ">= 0"),
        ({"vp1": [700, -200], "vp2": [700, -200], "pp": [640, 360]}, "same point"),
        ({"lines_u": [[0, 0, 1, 1]], "lines_v": [[0, 0, 1, 0], [0, 5, 1, 5]], "scale": 1}, "at least 2"),
        ({"lines_u": [[0, 0, 10, 10], [5, 0, 15, 10]], "lines_v": [[0, 0, 1, 0], [0, 5, 1, 5]]}, "reference"),
        ({"focal": 1000}, "unrecognised calibration"),
        ({"vp1": [700, -200], "vp2": [-3000, 400], "pp": [640, 360], "scale": -1}, "scale"),
    ],
)
def test_impossible_calibration_is_422_and_changes_nothing(client: httpx.Client, body: dict, reason: str) -> None:
    client.put("/cameras/c1", json=CAMERA)
    before = snapshot(client, "c1")
    r = client.put("/cameras/c1/calibration", json=body)
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"]
    assert snapshot(client, "c1") == before


def test_a_calibration_for_another_frame_size_is_422_and_changes_nothing(client: httpx.Client, store: Store) -> None:
    client.put("/cameras/c1", json=CAMERA)
    store.put_frame_jpeg("c1", jpeg(480, 270))  # the camera streams 480x270; VP was made on 1280x720
    before = snapshot(client, "c1")
    r = client.put("/cameras/c1/calibration", json=VP)
    assert r.status_code == 422, r.text
    assert "principal point (640, 360) lies outside the 480x270 frame" in r.json()["detail"]
    r = client.put("/cameras/c1/calibration", json={**VP, "image_size": [1280, 720]})
    assert r.status_code == 422 and "is for 1280x720 images but the frames are 480x270" in r.json()["detail"]
    assert snapshot(client, "c1") == before


def test_impossible_calibration_inside_camera_config(client: httpx.Client) -> None:
    r = client.put("/cameras/c1", json={**CAMERA, "calibration": {"vp1": [700, -200], "vp2": [3000, 400]}})
    assert r.status_code == 422
    assert "calibration" in r.json()["detail"] and "principal point" in r.json()["detail"]
    assert client.get("/cameras/c1").status_code == 404


# ---------------------------------------------------------------- bad input


BAD_REQUESTS: list[tuple[str, str, str, dict[str, Any], int, str]] = [
    # (name, method, path, httpx kwargs, expected status, text expected in detail)
    (
        "malformed JSON",
        "PUT",
        "/cameras/c1",
        {"content": b'{"source": ', "headers": {"content-type": "application/json"}},
        400,
        "malformed JSON",
    ),  # noqa: E501
    (
        "not JSON",
        "PUT",
        "/cameras/c1",
        {"content": b"source=x", "headers": {"content-type": "text/plain"}},
        415,
        "application/json",
    ),  # noqa: E501
    ("wrong type", "PUT", "/cameras/c1", {"json": {**CAMERA, "speed_limit_kmh": "fast"}}, 422, "speed_limit_kmh"),
    ("wrong type source", "PUT", "/cameras/c1", {"json": {**CAMERA, "source": 5}}, 422, "source"),
    ("unknown field", "PUT", "/cameras/c1", {"json": {**CAMERA, "sorce": "x"}}, 422, "sorce"),
    ("bad latitude", "PUT", "/cameras/c1", {"json": {**CAMERA, "location": {"lat": 123}}}, 422, "lat"),
    ("degenerate roi", "PUT", "/cameras/c1", {"json": {**CAMERA, "roi": [[0, 0], [1, 1], [2, 2]]}}, 422, "roi"),
    ("unknown threshold", "PUT", "/cameras/c1", {"json": {**CAMERA, "thresholds": {"ttc": 1}}}, 422, "ttc"),
    ("bad camera id", "PUT", "/cameras/bad%7Bid%7D", {"json": CAMERA}, 422, "cam_id"),
    ("oversized body", "PUT", "/cameras/c1", {"json": {**CAMERA, "name": "x" * 2_000_000}}, 413, "too large"),
    ("oversized chunked body", "PUT", "/cameras/c1", {"content": iter([b"{" + b" " * 600_000] * 3)}, 413, "too large"),
    ("unknown camera", "GET", "/cameras/nope", {}, 404, "unknown camera"),
    ("unknown camera calibration", "PUT", "/cameras/nope/calibration", {"json": VP}, 404, "unknown camera"),
    ("unknown camera delete", "DELETE", "/cameras/nope", {}, 404, "unknown camera"),
    ("unknown camera vehicles", "GET", "/cameras/nope/vehicles", {}, 404, "unknown camera"),
    ("bad alert type", "GET", "/alerts", {"params": {"type": "crash"}}, 422, "unknown alert type"),
    ("bad since", "GET", "/alerts", {"params": {"since": "yesterday"}}, 422, "since"),
    ("bad limit", "GET", "/alerts", {"params": {"limit": 0}}, 422, "limit"),
]


@pytest.mark.parametrize("case", BAD_REQUESTS, ids=[c[0] for c in BAD_REQUESTS])
def test_bad_input_is_a_clear_4xx_and_changes_nothing(client: httpx.Client, case: tuple) -> None:
    _, method, path, kwargs, status, text = case
    client.put("/cameras/c1", json=CAMERA)
    before = snapshot(client, "c1")
    r = client.request(method, path, **kwargs)
    assert r.status_code == status, r.text
    assert text in r.json()["detail"]
    assert snapshot(client, "c1") == before
    assert [c["id"] for c in client.get("/cameras").json()["cameras"]] == ["c1"]


# ---------------------------------------------------------------- keys and roles


def test_api_keys_and_roles(api_server: Callable[..., ApiServer]) -> None:
    api = api_server(api_keys=KEYS)
    with httpx.Client(base_url=api.api, timeout=10) as c:
        r = c.get("/cameras")
        assert r.status_code == 401 and "missing API key" in r.json()["detail"]
        assert r.headers["www-authenticate"] == "Bearer"
        assert c.get("/cameras", headers=hdr("not-a-key")).status_code == 401
        assert c.get("/cameras", headers={"Authorization": "Basic view-key-1"}).status_code == 401
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200  # probes stay open
        assert c.put("/cameras/c1", json=CAMERA, headers=hdr("oper-key-2")).status_code == 201
        before = c.get("/cameras/c1", headers=hdr("view-key-1")).json()
        # viewer reads, but may not write
        r = c.put("/cameras/c1", json={**CAMERA, "name": "hijacked"}, headers=hdr("view-key-1"))
        assert r.status_code == 403 and "operator" in r.json()["detail"]
        assert c.put("/cameras/c1/calibration", json=VP, headers=hdr("view-key-1")).status_code == 403
        assert c.delete("/cameras/c1", headers=hdr("view-key-1")).status_code == 403
        assert c.get("/cameras/c1", headers=hdr("view-key-1")).json() == before
        # operator changes cameras, not webhooks or keys
        hook = {"url": "http://127.0.0.1:9/hook", "secret": "s" * 20}
        assert c.post("/webhooks", json=hook, headers=hdr("oper-key-2")).status_code == 403
        assert c.get("/webhooks", headers=hdr("view-key-1")).status_code == 403
        assert c.post("/keys", json={"name": "x", "role": "viewer"}, headers=hdr("oper-key-2")).status_code == 403
        assert c.post("/webhooks", json=hook, headers=hdr("admin-key-3")).status_code == 201
        # admin-managed keys
        r = c.post("/keys", json={"name": "dash", "role": "viewer"}, headers=hdr("admin-key-3"))
        assert r.status_code == 201
        dash = r.json()["key"]
        assert c.get("/cameras", headers=hdr(dash)).status_code == 200
        assert c.delete("/cameras/c1", headers=hdr(dash)).status_code == 403
        assert c.get("/keys", headers=hdr("admin-key-3")).json() == [{"name": "dash", "role": "viewer"}]
        assert c.delete("/keys/dash", headers=hdr("admin-key-3")).status_code == 204
        assert c.get("/cameras", headers=hdr(dash)).status_code == 401
        assert c.get("/metrics").status_code == 401


def test_bad_api_key_config_is_refused() -> None:
    from api.auth import ApiKeyConfigError, parse_api_keys

    with pytest.raises(ApiKeyConfigError, match="ROLE:KEY"):
        parse_api_keys("root:abcdefgh12")
    with pytest.raises(ApiKeyConfigError, match="shorter"):
        parse_api_keys("viewer:abc")
    assert parse_api_keys(" viewer:K1aaaaaaaa , admin:K3:with:colons ") == [
        ("viewer", "K1aaaaaaaa"),
        ("admin", "K3:with:colons"),
    ]


def test_cors_configurable(api_server: Callable[..., ApiServer]) -> None:
    api = api_server(cors_origins="https://dash.example.org")
    pre = {"Origin": "https://dash.example.org", "Access-Control-Request-Method": "GET"}
    r = httpx.options(api.api + "/cameras", headers=pre)
    assert r.headers.get("access-control-allow-origin") == "https://dash.example.org"
    r = httpx.options(api.api + "/cameras", headers={**pre, "Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in r.headers


# ---------------------------------------------------------------- webhooks (registration)


PRIVATE_URLS = [
    "http://10.0.0.5/hook",
    "http://192.168.1.20:8080/hook",
    "http://172.16.3.4/hook",
    "http://169.254.169.254/latest/meta-data",
    "http://127.0.0.1:9000/hook",
    "http://[::1]:9000/hook",
    "http://[::ffff:10.0.0.1]/hook",
    "http://0.0.0.0/hook",
    "http://localhost:9000/hook",
]


def test_webhook_to_private_address_refused(api_server: Callable[..., ApiServer]) -> None:
    api = api_server(webhook_allowlist="")  # not even 127.0.0.1
    with httpx.Client(base_url=api.api, timeout=10) as c:
        for url in PRIVATE_URLS:
            r = c.post("/webhooks", json={"url": url, "secret": "s" * 20})
            assert r.status_code == 422, (url, r.text)
            detail = r.json()["detail"]
            assert "CRASHCAST_WEBHOOK_ALLOWLIST" in detail or "not a unicast" in detail, url
        assert c.get("/webhooks").json() == {"webhooks": []}


@pytest.mark.parametrize(
    ("body", "text"),
    [
        ({"url": "ftp://example.org/x", "secret": "s" * 20}, "http:// or https://"),
        ({"url": "http://user:pw@example.org/x", "secret": "s" * 20}, "credentials"),
        ({"url": "http://127.0.0.1:9/x", "secret": "short"}, "secret"),
        ({"url": "http://127.0.0.1:9/x", "types": ["crash"]}, "types"),
    ],
)
def test_webhook_bad_registration(client: httpx.Client, body: dict, text: str) -> None:
    r = client.post("/webhooks", json=body)
    assert r.status_code == 422 and text in r.json()["detail"], r.text
    assert client.get("/webhooks").json() == {"webhooks": []}


def test_webhook_registration_hides_secret(client: httpx.Client) -> None:
    r = client.post("/webhooks", json={"url": "http://127.0.0.1:9/hook", "types": ["crash_detected"]})
    assert r.status_code == 201
    created = r.json()
    assert len(created["secret"]) >= 16  # generated, shown once
    listed = client.get("/webhooks").json()["webhooks"]
    assert [w["id"] for w in listed] == [created["id"]] and "secret" not in listed[0]
    assert client.get(f"/webhooks/{created['id']}/deliveries").json() == {"webhook": created["id"], "deliveries": []}
    assert client.get("/webhooks/nope/deliveries").status_code == 404
    assert client.delete(f"/webhooks/{created['id']}").status_code == 204
    assert client.get("/webhooks").json() == {"webhooks": []}


# ---------------------------------------------------------------- live


def veh(vid: int, x: float, y: float = 0.0) -> VehicleState:
    fp = [(x, y), (x + 4.0, y), (x + 4.0, y + 2.0), (x, y + 2.0)]
    return VehicleState(
        id=vid, cls="car", x_m=x + 2, y_m=y + 1, speed_kmh=72.0, footprint_m=fp, image_box=(10, 20, 50, 60),
        pred={"0.5": (x + 12, y + 1)},
    )  # fmt: skip


def test_live_vehicles_gaps_danger_hotspots_frames(client: httpx.Client, store: Store) -> None:
    client.put("/cameras/c1", json=CAMERA)
    for path in ("vehicles", "gaps", "danger-map", "danger-map.png", "frame.jpg"):
        r = client.get(f"/cameras/c1/{path}")
        assert r.status_code == 404 and "c1" in r.json()["detail"], path
    # three cars in a lane: gaps 6 m (1 -> 2) and 10 m (2 -> 3), and one 2.5 m to the side of car 1
    state = FrameState(frame=42, t=1.68, vehicles=[veh(1, 0), veh(2, 10), veh(3, 24), veh(4, 0, 4.5)], captured_at=1e9)
    store.publish_state("c1", state)
    got = client.get("/cameras/c1/vehicles").json()
    assert got == json.loads(state.model_dump_json(by_alias=True))
    assert got["vehicles"][0]["class"] == "car"
    gaps = client.get("/cameras/c1/gaps", params={"max_m": 8}).json()
    assert {(p["a"], p["b"]): p["gap_m"] for p in gaps["pairs"]} == pytest.approx(
        {(1, 4): 2.5, (1, 2): 6.0, (2, 4): 6.5}
    )
    nearest = {n["id"]: (n["neighbour"], n["gap_m"]) for n in gaps["nearest"]}
    assert nearest[1] == (4, pytest.approx(2.5)) and nearest[3] == (2, pytest.approx(10.0))
    danger = {"origin_m": [0.0, -2.0], "cell_m": 0.25, "shape": [2, 3], "danger": [[0, 0.5, 1.0], [0.25, 0, 0]]}
    store.put_danger_map("c1", danger)
    assert client.get("/cameras/c1/danger-map").json() == danger
    r = client.get("/cameras/c1/danger-map.png")
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert r.headers["content-type"] == "image/png" and img.shape[0] * 3 == img.shape[1] * 2
    # the hottest cell (row 0, col 2) is brighter than a zero cell; rows are flipped (y up)
    k = img.shape[1] // 3
    assert img[-1 - k // 2, 2 * k + k // 2].sum() > img[-1 - k // 2, k // 2].sum()
    store.add_hotspots("c1", [(5, 1), (5, 1), (2, 0)], cell_m=2.0)
    hs = client.get("/cameras/c1/hotspots").json()
    assert hs["cells"][0] == {"ix": 5, "iy": 1, "score": 2.0, "x_m": 11.0, "y_m": 3.0} and len(hs["cells"]) == 2
    frame = jpeg(320, 240)
    store.put_frame_jpeg("c1", frame)
    r = client.get("/cameras/c1/frame.jpg")
    assert r.content == frame and r.headers["content-type"] == "image/jpeg"


def test_mjpeg_stream(client: httpx.Client, store: Store) -> None:
    client.put("/cameras/c1", json=CAMERA)
    frames = [jpeg(64, 48), jpeg(80, 60)]
    store.put_frame_jpeg("c1", frames[0])
    with client.stream("GET", "/cameras/c1/stream.mjpg", params={"max_frames": 2, "fps": 50}) as r:
        assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
        chunks = r.iter_bytes()
        buf = b""
        while buf.count(b"--crashcastframe") < 1:
            buf += next(chunks)
        store.put_frame_jpeg("c1", frames[1])  # a new frame is pushed as soon as it is stored
        for chunk in chunks:
            buf += chunk
    parts = [p for p in buf.split(b"--crashcastframe\r\n") if p]
    bodies = [p.split(b"\r\n\r\n", 1)[1].removesuffix(b"\r\n") for p in parts]
    assert bodies == frames


# ---------------------------------------------------------------- alerts over REST


def test_alerts_rest_filters_and_paging(client: httpx.Client, store: Store) -> None:
    client.put("/cameras/c1", json=CAMERA)
    client.put("/cameras/c2", json={**CAMERA, "name": "Exit 7"})
    sids = []
    for i in range(12):
        kind = "crash_detected" if i % 4 == 0 else "conflict"
        a = Alert(id=f"i{i}", type=kind, frame=i, t=i, vehicles=[1, 2], location_m=(i, 0), severity=0.9)
        sids.append(store.publish_alert("c1" if i < 8 else "c2", a))
    page = client.get("/alerts", params={"limit": 5}).json()
    assert [e["stream_id"] for e in page["alerts"]] == sids[::-1][:5] and page["order"] == "desc"
    page2 = client.get("/alerts", params={"limit": 5, "before": page["next"]}).json()
    assert [e["stream_id"] for e in page2["alerts"]] == sids[::-1][5:10]
    crash = client.get("/alerts", params={"type": "crash_detected", "since": "0"}).json()
    assert [e["alert"]["id"] for e in crash["alerts"]] == ["i0", "i4", "i8"] and crash["next"] is None
    c2 = client.get("/alerts", params={"camera": "c2", "since": "0"}).json()["alerts"]
    assert [e["alert"]["id"] for e in c2] == ["i8", "i9", "i10", "i11"]
    assert {e["alert"]["camera_name"] for e in c2} == {"Exit 7"}
    assert c2[0]["alert"]["camera_location"] == CAMERA["location"]
    multi = client.get("/alerts", params=[("type", "crash_detected"), ("type", "conflict"), ("camera", "c2")]).json()
    assert len(multi["alerts"]) == 4
    assert client.get("/alerts", params={"camera": "nope"}).status_code == 404


# ---------------------------------------------------------------- health and metrics


def test_health_and_metrics(client: httpx.Client, store: Store) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ok", "redis": "ok"}
    client.put("/cameras/c1", json=CAMERA)
    store.record_frame("c1", frames=3, dropped=2, stage_seconds={"detect": 0.02})
    store.record_frame("c1", frames=1, stage_seconds={"detect": 0.2})
    store.publish_alert(
        "c1", Alert(id="x", type="speeding", frame=1, t=0, vehicles=[1], location_m=(0, 0), severity=0.2)
    )
    text = client.get("/metrics").text
    lines = set(text.splitlines())
    assert 'crashcast_frames_total{camera="c1"} 4' in lines
    assert 'crashcast_frames_dropped_total{camera="c1"} 2' in lines
    assert 'crashcast_alerts_total{camera="c1",type="speeding"} 1' in lines
    assert 'crashcast_stage_seconds_bucket{camera="c1",stage="detect",le="0.025"} 1' in lines
    assert 'crashcast_stage_seconds_bucket{camera="c1",stage="detect",le="0.25"} 2' in lines
    assert 'crashcast_stage_seconds_bucket{camera="c1",stage="detect",le="+Inf"} 2' in lines
    assert 'crashcast_stage_seconds_count{camera="c1",stage="detect"} 2' in lines
    assert 'crashcast_webhook_deliveries_total{outcome="delivered"} 0' in lines
    assert any(
        ln.startswith('crashcast_api_requests_total{method="PUT",route="/api/v1/cameras/{cam_id}"') for ln in lines
    )


def test_openapi_documents_the_contract(client: httpx.Client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for p in [
        "/api/v1/cameras",
        "/api/v1/cameras/{cam_id}",
        "/api/v1/cameras/{cam_id}/status",
        "/api/v1/cameras/{cam_id}/calibration",
        "/api/v1/cameras/{cam_id}/vehicles",
        "/api/v1/cameras/{cam_id}/gaps",
        "/api/v1/cameras/{cam_id}/danger-map",
        "/api/v1/cameras/{cam_id}/danger-map.png",
        "/api/v1/cameras/{cam_id}/hotspots",
        "/api/v1/cameras/{cam_id}/frame.jpg",
        "/api/v1/cameras/{cam_id}/stream.mjpg",
        "/api/v1/alerts",
        "/api/v1/webhooks",
        "/api/v1/webhooks/{webhook_id}/deliveries",
        "/api/v1/healthz",
        "/api/v1/readyz",
        "/api/v1/metrics",
    ]:
        assert p in paths, p
    assert set(paths["/api/v1/cameras/{cam_id}"]) == {"put", "get", "delete"}
    assert set(paths["/api/v1/webhooks"]) == {"post", "get"}


# ---------------------------------------------------------------- the command


def test_crashcast_api_command_with_embedded_redis(tmp_path: Path) -> None:
    """``crashcast api --data-dir`` starts its own Redis there, and stops it (data saved) on SIGTERM."""
    import os
    import signal
    import subprocess
    import sys

    from service.redis_server import EmbeddedRedis, free_port

    data = tmp_path / "data"
    env = {k: v for k, v in os.environ.items() if not k.startswith("CRASHCAST_")}

    def serve() -> tuple[subprocess.Popen[bytes], str]:
        port = free_port()
        proc = subprocess.Popen(
            [sys.executable, "-m", "crashcast", "api", "--port", str(port), "--data-dir", str(data)],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        base = f"http://127.0.0.1:{port}/api/v1"
        wait_until(lambda: httpx.get(base + "/readyz", timeout=1).status_code == 200, 30, "crashcast api")
        return proc, base

    proc, base = serve()
    try:
        assert httpx.put(base + "/cameras/c1", json=CAMERA).status_code == 201
        redis_url = json.loads((data / "redis.json").read_text())["url"]
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) in (0, 128 + signal.SIGTERM), proc.stderr.read().decode()[-2000:]
    assert not (data / "redis.json").exists() and (data / "dump.rdb").exists()
    with pytest.raises(redis.ConnectionError):
        redis.Redis.from_url(redis_url, socket_connect_timeout=0.5).ping()  # its Redis is gone too
    # The data stayed in the folder (restarting the command itself is slow; the server is what matters).
    with EmbeddedRedis(data) as srv:
        assert Store(redis.Redis.from_url(srv.url)).get_camera("c1")[0].name == "Gate 4"


def test_dashboard_is_served(client: httpx.Client, api: ApiServer) -> None:
    r = httpx.get(api.base_url + "/", follow_redirects=True)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert str(r.url).endswith("/dashboard/")
