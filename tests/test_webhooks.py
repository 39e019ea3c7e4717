"""Webhooks: the signature scheme, back-off and address checks (pure), and delivery end to end with a
real uvicorn, a real Redis and a real HTTP receiver (down for a while, Redis restarted, API restarted)."""

from __future__ import annotations

import hashlib
import hmac
import json
import random
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest
from _svc import ApiServer, WebhookReceiver, wait_until
from websockets.sync.client import connect

from service.redis_server import EmbeddedRedis
from service.schemas import Alert
from service.store import Store
from service.webhooks import (
    WebhookURLError,
    backoff_delay,
    check_webhook_url,
    parse_allowlist,
    sign,
    signature_headers,
    verify_signature,
)

SECRET = "an-example-secret-of-some-length"
CAMERA = {"source": "x.mp4", "name": "Gate 4", "location": {"lat": 49.2, "lon": 16.6, "road": "D1", "direction": "N"}}


def alert(i: int, kind: str = "crash_detected", update: int = 0) -> Alert:
    return Alert(
        id=f"inc-{i}", type=kind, frame=i, t=i / 25, vehicles=[3, 4], location_m=(12.5, 1.0), severity=0.9,
        update=update,
    )  # fmt: skip


# ---------------------------------------------------------------- signing (pure)


def test_signature_is_hmac_sha256_over_timestamp_and_body() -> None:
    body = b'{"alert":{"id":"inc-1"}}'
    expected = hmac.new(SECRET.encode(), b"1700000000." + body, hashlib.sha256).hexdigest()
    assert sign(SECRET, 1700000000, body) == f"v1={expected}"
    h = signature_headers(SECRET, body, "inc-1", 2, now=1700000000.7)
    assert h["X-Crashcast-Timestamp"] == "1700000000" and h["X-Crashcast-Signature"] == f"v1={expected}"
    assert h["Idempotency-Key"] == "inc-1:2" and h["X-Crashcast-Alert-Id"] == "inc-1"
    ok = verify_signature(SECRET, body, "1700000000", f"v1={expected}", now=1700000100)
    assert ok
    assert not verify_signature(SECRET, body + b" ", "1700000000", f"v1={expected}", now=1700000100)  # body changed
    assert not verify_signature("other-secret-xxxxxxxx", body, "1700000000", f"v1={expected}", now=1700000100)
    assert not verify_signature(SECRET, body, "1700000001", f"v1={expected}", now=1700000100)  # timestamp changed
    assert not verify_signature(SECRET, body, "1700000000", f"v1={expected}", now=1700001000)  # replayed too late
    assert not verify_signature(SECRET, body, None, f"v1={expected}")
    assert not verify_signature(SECRET, body, "soon", f"v1={expected}")
    assert verify_signature(SECRET, body, "1700000000", f"v1=00, v1={expected}", now=1700000000)  # rotation


def test_backoff_is_exponential_capped_and_jittered() -> None:
    rng = random.Random(1)
    for attempt, full in [(1, 1.0), (2, 2.0), (3, 4.0), (6, 32.0), (7, 60.0), (30, 60.0)]:
        delays = [backoff_delay(attempt, 1.0, 60.0, rng) for _ in range(200)]
        assert min(delays) >= full / 2 and max(delays) <= full
        assert max(delays) - min(delays) > full / 4  # jittered, not in lockstep


# ---------------------------------------------------------------- address checks (pure)


def test_address_checks() -> None:
    none = parse_allowlist("")
    check_webhook_url("https://93.184.216.34/hook", none)  # public
    check_webhook_url("http://[2606:2800:220:1:248:1893:25c8:1946]/x", none)
    for url in [
        "http://127.0.0.1/x",
        "http://10.1.2.3/x",
        "http://100.64.0.1/x",  # carrier-grade NAT
        "http://169.254.169.254/x",  # cloud metadata
        "http://[fd00::1]/x",
        "http://[fe80::1]/x",
        "http://[::ffff:192.168.0.1]/x",
        "http://224.0.0.1/x",
        "http://0.0.0.0/x",
    ]:
        with pytest.raises(WebhookURLError):
            check_webhook_url(url, none)
    allow = parse_allowlist("127.0.0.1, 10.0.0.0/8, hooks.internal")
    check_webhook_url("http://127.0.0.1:8080/x", allow)
    check_webhook_url("http://10.200.1.1/x", allow)
    with pytest.raises(WebhookURLError, match="192.168.1.1"):
        check_webhook_url("http://192.168.1.1/x", allow)

    # Host names are resolved; every address must pass (the resolver is the system edge, faked here).
    def resolver(host: str, port: int) -> list[str]:
        return {"hooks.internal": ["10.0.0.7"], "mixed.example": ["93.184.216.34", "10.0.0.7"]}[host]

    check_webhook_url("http://hooks.internal/x", allow, resolver)  # allow-listed by name
    with pytest.raises(WebhookURLError, match="10.0.0.7"):
        check_webhook_url("http://mixed.example/x", none, resolver)
    with pytest.raises(WebhookURLError, match="http:// or https://"):
        check_webhook_url("gopher://93.184.216.34/", none)


# ---------------------------------------------------------------- delivery end to end


def register(api: ApiServer, url: str, **kw: Any) -> dict[str, Any]:
    r = httpx.post(f"{api.api}/webhooks", json={"url": url, "secret": SECRET, **kw})
    assert r.status_code == 201, r.text
    return r.json()


def verified(rec: WebhookReceiver) -> dict[str, dict[str, Any]]:
    """Alerts received, by idempotency key, each with a valid signature (asserted)."""
    out = {}
    for r in list(rec.received):
        sig_ok = verify_signature(
            SECRET, r.body, r.headers["x-crashcast-timestamp"], r.headers["x-crashcast-signature"]
        )
        assert sig_ok, r.headers
        body = json.loads(r.body)
        key = r.headers["idempotency-key"]
        assert key == f"{body['alert']['id']}:{body['alert']['update']}"
        out[key] = body
    return out


def test_alert_reaches_websocket_and_signed_webhook(
    api: ApiServer, store: Store, webhook_receiver: Callable[[], WebhookReceiver]
) -> None:
    httpx.put(f"{api.api}/cameras/c1", json=CAMERA)
    crash_hook, all_hook = webhook_receiver(), webhook_receiver()
    wh = register(api, crash_hook.url, types=["crash_detected"])
    register(api, all_hook.url)
    with connect(f"{api.ws_url}/api/v1/ws/alerts") as ws:
        json.loads(ws.recv(timeout=5))
        sid = store.publish_alert("c1", alert(1))
        store.publish_alert("c1", alert(2, kind="speeding"))
        msg = json.loads(ws.recv(timeout=5))
        assert msg["type"] == "alert" and msg["stream_id"] == sid
    got = wait_until(lambda: verified(crash_hook), 10, "the crash webhook")
    body = got["inc-1:0"]
    assert body["stream_id"] == sid and body["webhook"] == wh["id"]
    assert body["alert"]["camera_name"] == "Gate 4" and body["alert"]["camera_location"]["road"] == "D1"
    assert body["alert"]["type"] == "crash_detected"
    wait_until(lambda: len(verified(all_hook)) == 2, 10, "both alerts at the catch-all webhook")
    time.sleep(0.5)
    assert list(verified(crash_hook)) == ["inc-1:0"]  # the speeding alert is not this subscriber's type
    log = httpx.get(f"{api.api}/webhooks/{wh['id']}/deliveries").json()["deliveries"]
    assert [(d["stream_id"], d["outcome"], d["http_status"], d["attempt"]) for d in log] == [(sid, "delivered", 200, 1)]


def test_receiver_down_for_a_while_gets_every_alert_later(
    api: ApiServer, store: Store, webhook_receiver: Callable[[], WebhookReceiver]
) -> None:
    httpx.put(f"{api.api}/cameras/c1", json=CAMERA)
    rec = webhook_receiver()
    wh = register(api, rec.url)
    rec.stop()  # connection refused from now on
    keys = {f"inc-{i}:{u}" for i in range(6) for u in (0, 1)}
    for i in range(6):
        store.publish_alert("c1", alert(i))
        store.publish_alert("c1", alert(i, update=1))  # an update of the same incident is its own message

    def retrying() -> bool:
        log = httpx.get(f"{api.api}/webhooks/{wh['id']}/deliveries", params={"limit": 1000}).json()["deliveries"]
        return len({d["stream_id"] for d in log if d["outcome"] == "retrying" and d["attempt"] >= 2}) == 12

    wait_until(retrying, 15, "a second failed attempt of every alert")
    rec.start()  # back, same port
    wait_until(lambda: set(verified(rec)) == keys, 20, "every alert after the outage")
    log = httpx.get(f"{api.api}/webhooks/{wh['id']}/deliveries", params={"limit": 1000}).json()["deliveries"]
    delivered = [d for d in log if d["outcome"] == "delivered"]
    assert len({d["stream_id"] for d in delivered}) == 12 and all(d["attempt"] >= 3 for d in delivered)
    assert all(d["error"] for d in log if d["outcome"] == "retrying")
    wait_until(lambda: "crashcast_webhook_retry_queue 0" in httpx.get(f"{api.api}/metrics").text, 5, "empty queue")


def test_gives_up_after_max_attempts(
    api_server: Callable[..., ApiServer], store: Store, webhook_receiver: Callable[[], WebhookReceiver]
) -> None:
    # Own key prefix: the module's shared API (another replica, other settings) must not take part.
    api = api_server(webhook_max_attempts=3, redis_prefix="iso")
    store = Store(store.client, prefix="iso")
    rec = webhook_receiver()
    rec.status = 500
    wh = register(api, rec.url)
    sid = store.publish_alert("c1", alert(1))

    def outcomes() -> list[tuple[int, str, int | None]] | None:
        log = httpx.get(f"{api.api}/webhooks/{wh['id']}/deliveries").json()["deliveries"]
        out = [(d["attempt"], d["outcome"], d["http_status"]) for d in reversed(log) if d["stream_id"] == sid]
        return out if out and out[-1][1] == "gave_up" else None

    assert wait_until(outcomes, 15, "giving up") == [(1, "retrying", 500), (2, "retrying", 500), (3, "gave_up", 500)]


def test_redis_restart_under_the_api_loses_no_alert(
    api: ApiServer, store: Store, redis_server: EmbeddedRedis, webhook_receiver: Callable[[], WebhookReceiver]
) -> None:
    httpx.put(f"{api.api}/cameras/c1", json=CAMERA)
    rec = webhook_receiver()
    register(api, rec.url)
    with connect(f"{api.ws_url}/api/v1/ws/alerts") as ws:
        json.loads(ws.recv(timeout=5))
        sids = [store.publish_alert("c1", alert(i)) for i in range(3)]
        redis_server.stop()  # Redis goes away (saving, as a restart would)
        assert httpx.get(f"{api.api}/readyz").status_code == 503
        r = httpx.get(f"{api.api}/cameras")
        assert r.status_code == 503 and "Redis unavailable" in r.json()["detail"]
        time.sleep(0.5)
        redis_server.start()  # same port, same data
        wait_until(lambda: httpx.get(f"{api.api}/readyz").status_code == 200, 10, "readiness after the restart")
        sids += [wait_until(lambda i=i: store.publish_alert("c1", alert(i)), 5, "publish") for i in range(3, 6)]
        got: list[str] = []
        while len(got) < 6:
            m = json.loads(ws.recv(timeout=10))
            if m["type"] == "alert":
                got.append(m["stream_id"])
        assert got == sids  # the same socket, every alert once, in order
    wait_until(lambda: len(verified(rec)) == 6, 20, "all six alerts at the webhook")
    assert {b["stream_id"] for b in verified(rec).values()} == set(sids)
    assert httpx.get(f"{api.api}/cameras/c1").json()["config"]["name"] == "Gate 4"


def test_alerts_published_while_no_api_runs_are_delivered_when_one_starts(
    api_server: Callable[..., ApiServer], store: Store, webhook_receiver: Callable[[], WebhookReceiver]
) -> None:
    rec = webhook_receiver()
    # Own key prefix: the module's shared API would otherwise be a replica that is still running.
    store = Store(store.client, prefix="iso")
    first = api_server(redis_prefix="iso")
    register(first, rec.url)
    sid0 = store.publish_alert("c1", alert(0))
    wait_until(lambda: verified(rec), 10, "first delivery")
    first.stop()  # every API replica is down; workers keep publishing
    sids = [store.publish_alert("c1", alert(i)) for i in range(1, 5)]
    time.sleep(0.3)
    assert len(verified(rec)) == 1
    api_server(redis_prefix="iso")  # a new replica joins the consumer group and delivers the backlog
    wait_until(lambda: len(verified(rec)) == 5, 15, "the backlog")
    assert sorted(b["stream_id"] for b in verified(rec).values()) == sorted([sid0, *sids])
