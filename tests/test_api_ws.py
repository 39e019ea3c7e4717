"""WebSockets against a real uvicorn and a real Redis: live alerts, resume with last_id, states, keys."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import httpx
import pytest
from _svc import ApiServer
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from service.schemas import Alert, FrameState
from service.store import Store

CAMERA = {
    "source": "file.mp4",
    "name": "Gate 4",
    "location": {"lat": 49.2, "lon": 16.6, "road": "D1", "direction": "N"},
}


def alert(i: int, kind: str = "conflict") -> Alert:
    return Alert(id=f"inc-{i}", type=kind, frame=i, t=i / 25, vehicles=[1, 2], location_m=(i, 0.0), severity=0.8)


def recv(ws: ClientConnection, timeout: float = 5.0) -> dict[str, Any]:
    return json.loads(ws.recv(timeout=timeout))


def recv_alerts(ws: ClientConnection, n: int, timeout: float = 5.0) -> list[dict[str, Any]]:
    """The next ``n`` alert messages (heartbeats in between are skipped)."""
    out = []
    while len(out) < n:
        msg = recv(ws, timeout)
        if msg["type"] == "alert":
            out.append(msg)
        else:
            assert msg["type"] == "heartbeat", msg
    return out


def next_non_heartbeat(ws: ClientConnection, wait_s: float) -> dict[str, Any] | None:
    """None when only heartbeats arrive within ``wait_s`` (proves nothing else was sent)."""
    heartbeats = 0
    while True:
        try:
            msg = recv(ws, wait_s)
        except TimeoutError:
            return None
        if msg["type"] != "heartbeat":
            return msg
        heartbeats += 1
        if heartbeats >= 2:
            return None


def setup_cameras(api: ApiServer) -> None:
    for cam in ("c1", "c2"):
        r = httpx.put(f"{api.api}/cameras/{cam}", json={**CAMERA, "name": f"Camera {cam}"})
        assert r.status_code in (200, 201)


def test_alerts_reach_ws_and_resume_gets_each_missed_alert_once(api: ApiServer, store: Store) -> None:
    setup_cameras(api)
    url = f"{api.ws_url}/api/v1/ws/alerts"
    with connect(url) as ws:
        hello = recv(ws)
        assert hello["type"] == "hello" and hello["stream"] == "alerts"
        sent = [store.publish_alert("c1" if i % 2 else "c2", alert(i)) for i in range(5)]
        got = recv_alerts(ws, 5)
        assert [m["stream_id"] for m in got] == sent
        assert [m["alert"]["id"] for m in got] == [f"inc-{i}" for i in range(5)]
        # every alert carries the camera's name and location, so a dispatcher knows where to send help
        assert got[1]["alert"]["camera"] == "c1" and got[1]["alert"]["camera_name"] == "Camera c1"
        assert got[1]["alert"]["camera_location"] == CAMERA["location"]
        last_seen = got[-1]["stream_id"]
    # The dashboard is away while 7 more alerts happen ...
    missed = [store.publish_alert("c1", alert(i)) for i in range(5, 12)]
    with connect(f"{url}?last_id={last_seen}") as ws:
        assert recv(ws)["last_id"] == last_seen
        got = recv_alerts(ws, 7)
        assert [m["stream_id"] for m in got] == missed  # every missed alert, in order
        live = store.publish_alert("c2", alert(12))
        assert recv_alerts(ws, 1)[0]["stream_id"] == live  # then the live feed, without a seam
        assert next_non_heartbeat(ws, 1.0) is None  # and nothing twice
    # last_id=0 replays everything kept
    with connect(f"{url}?last_id=0") as ws:
        recv(ws)
        assert [m["stream_id"] for m in recv_alerts(ws, 13)] == sent + missed + [live]


def test_ws_camera_filter_and_heartbeat(api: ApiServer, store: Store) -> None:
    setup_cameras(api)
    with connect(f"{api.ws_url}/api/v1/ws/alerts?cameras=c2") as ws:
        recv(ws)
        ids = [store.publish_alert(cam, alert(i)) for i, cam in enumerate(["c1", "c2", "c1", "c2"])]
        got = recv_alerts(ws, 2)
        assert [m["stream_id"] for m in got] == [ids[1], ids[3]]
        hb = recv(ws, 3.0)  # idle: heartbeats (0.5 s in the tests), carrying the resume point
        assert hb["type"] == "heartbeat" and hb["last_id"] == ids[3]


def test_ws_camera_states_and_resume(api: ApiServer, store: Store) -> None:
    setup_cameras(api)
    url = f"{api.ws_url}/api/v1/ws/cameras/c1"
    with connect(url) as ws:
        recv(ws)
        sids = [store.publish_state("c1", FrameState(frame=i, t=i / 25, camera="c1")) for i in range(3)]
        store.publish_state("c2", FrameState(frame=99, t=0))  # another camera: not on this socket
        got = []
        while len(got) < 3:
            m = recv(ws)
            if m["type"] == "state":
                got.append(m)
        assert [m["stream_id"] for m in got] == sids and [m["state"]["frame"] for m in got] == [0, 1, 2]
    more = [store.publish_state("c1", FrameState(frame=i, t=i / 25)) for i in range(3, 6)]
    with connect(f"{url}?last_id={sids[-1]}") as ws:
        recv(ws)
        frames = []
        while len(frames) < 3:
            m = recv(ws)
            if m["type"] == "state":
                frames.append((m["stream_id"], m["state"]["frame"]))
        assert frames == list(zip(more, [3, 4, 5], strict=True))


def _status(url: str, **kw: Any) -> int:
    try:
        with connect(url, **kw) as ws:
            recv(ws)
            return 101
    except InvalidStatus as err:
        return err.response.status_code


def test_ws_keys_and_bad_parameters(api_server: Callable[..., ApiServer], store: Store) -> None:
    api = api_server(api_keys="viewer:view-key-1,admin:admin-key-3")
    httpx.put(f"{api.api}/cameras/c1", json=CAMERA, headers={"Authorization": "Bearer admin-key-3"})
    base = f"{api.ws_url}/api/v1/ws"
    assert _status(f"{base}/alerts") == 401
    assert _status(f"{base}/alerts?token=wrong") == 401
    assert _status(f"{base}/alerts?token=view-key-1") == 101
    assert _status(f"{base}/alerts", additional_headers={"Authorization": "Bearer view-key-1"}) == 101
    assert _status(f"{base}/cameras/c1?token=view-key-1") == 101
    assert _status(f"{base}/cameras/c1") == 401
    assert _status(f"{base}/cameras/nope?token=view-key-1") == 404
    assert _status(f"{base}/alerts?token=view-key-1&last_id=yesterday") == 422
    assert _status(f"{base}/alerts?token=view-key-1&cameras=a%7Bb%7D") == 422


def test_slow_client_is_closed_and_resumes_without_loss(api_server: Callable[..., ApiServer], store: Store) -> None:
    api = api_server(ws_queue_max=5)
    httpx.put(f"{api.api}/cameras/c1", json=CAMERA)
    url = f"{api.ws_url}/api/v1/ws/alerts"
    got: list[str] = []
    with connect(url) as ws:
        recv(ws)
        # 200 alerts land in one transaction, so the API's reader gets them in one batch: far more than
        # this client's queue (5) holds.
        pipe = store.client.pipeline(transaction=True)
        for i in range(200):
            store._publish_alert_global(pipe, "c1", alert(i))
        sids = [s.decode() for s in pipe.execute()]
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                m = recv(ws)
                if m["type"] == "alert":
                    got.append(m["stream_id"])
    assert closed.value.rcvd.code == 1013 and "last_id=" in closed.value.rcvd.reason
    assert got == sids[: len(got)] and len(got) < 200
    with connect(f"{url}?last_id={got[-1] if got else '0'}") as ws2:
        recv(ws2)
        while len(got) < 200:
            m = recv(ws2)
            if m["type"] == "alert":
                got.append(m["stream_id"])
    assert got == sids


@pytest.mark.parametrize("path", ["/api/v1/ws/alerts", "/api/v1/ws/cameras/c1"])
def test_ws_hello_without_last_id_sends_only_new(api: ApiServer, store: Store, path: str) -> None:
    setup_cameras(api)
    store.publish_alert("c1", alert(0))
    store.publish_state("c1", FrameState(frame=0, t=0))
    with connect(api.ws_url + path) as ws:
        recv(ws)
        assert next_non_heartbeat(ws, 0.8) is None
