"""WebSockets: ``/ws/alerts`` (all cameras or some) and ``/ws/cameras/{id}`` (per-frame states).

Each API process reads a Redis stream once per stream (a `StreamHub`: one blocking XREAD loop) and
fans entries out to its clients' bounded queues, so 200 dashboards cost one Redis reader, not 200.

Resume: every message carries ``stream_id``; a client reconnecting with ``last_id=<the last
stream_id it saw>`` first gets everything after it from the stream (XRANGE), then the live feed,
with ids at or below what it was sent skipped -- every missed entry exactly once, in order (as
long as the stream still holds it: alert streams are bounded by MAXLEN).  Without ``last_id`` a
client gets only what comes after it connected; ``last_id=0`` replays all that is kept.

Messages (JSON text frames):

* ``{"type": "hello", "stream": ..., "last_id": "<id>"}`` first;
* ``{"type": "alert", "stream_id": "<id>", "alert": {...}}`` on ``/ws/alerts``;
* ``{"type": "state", "stream_id": "<id>", "state": {...}}`` on ``/ws/cameras/{id}``;
* ``{"type": "heartbeat", "t": <unix s>, "last_id": "<id>"}`` when idle for ``CRASHCAST_WS_HEARTBEAT_S``.

A client that falls more than ``CRASHCAST_WS_QUEUE_MAX`` messages behind is closed with code 1013;
it reconnects with its ``last_id`` and loses nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

import redis.exceptions
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from api.auth import ws_principal
from api.webhook_dispatcher import stop_task
from service.camera_config import CAMERA_ID_RE
from service.store import AsyncStore, parse_id

log = logging.getLogger("crashcast.api.ws")
router = APIRouter()

Entry = tuple[str, dict[str, bytes]]


class Subscriber:
    def __init__(self, maxsize: int) -> None:
        self.queue: asyncio.Queue[Entry] = asyncio.Queue(maxsize)
        self.overflow = False

    def push(self, entry: Entry) -> None:
        if self.overflow:
            return
        try:
            self.queue.put_nowait(entry)
        except asyncio.QueueFull:
            self.overflow = True
            # Wake the consumer so it notices and closes the connection.
            with contextlib.suppress(asyncio.QueueEmpty):
                self.queue.get_nowait()
            self.queue.put_nowait(("", {}))


class StreamHub:
    """One XREAD loop on one stream, fanned out to subscribers."""

    def __init__(self, store: AsyncStore, key: str, queue_max: int, on_empty: Any = None) -> None:
        self.store = store
        self.key = key
        self.queue_max = queue_max
        self.subs: set[Subscriber] = set()
        self.last_id: str | None = None
        self.task: asyncio.Task[None] | None = None
        self.on_empty = on_empty
        self._stop_flag: list[bool] = [False]  # one flag per reader task (see `stop`)

    async def subscribe(self) -> tuple[Subscriber, str]:
        """Join; returns the subscriber and the id after which its queue is complete."""
        if self.last_id is None:
            self.last_id = await self.store.last_id(self.key)
        sub = Subscriber(self.queue_max)
        self.subs.add(sub)
        if self.task is None or self.task.done():
            self._stop_flag = [False]
            self.task = asyncio.create_task(self._run(self._stop_flag), name=f"hub:{self.key}")
        return sub, self.last_id

    def unsubscribe(self, sub: Subscriber) -> None:
        self.subs.discard(sub)
        if not self.subs and self.on_empty is not None:
            self.on_empty(self)

    def halt(self) -> None:
        """Stop the reader without waiting (the flag too: a cancellation can be lost on Python 3.11)."""
        self._stop_flag[0] = True
        if self.task is not None:
            self.task.cancel()
            self.task = None

    async def _run(self, stop_flag: list[bool]) -> None:
        delay = 0.05
        while not stop_flag[0]:
            try:
                assert self.last_id is not None
                entries = await self.store.xread(self.key, self.last_id, count=500, block_ms=1000)
                delay = 0.05
            except asyncio.CancelledError:
                raise
            except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OSError) as err:
                log.warning("stream %s: Redis unavailable (%s); retrying in %.2f s", self.key, err, delay)
                await asyncio.sleep(delay)
                delay = min(2.0, delay * 2)
                continue
            except Exception:  # a bug or an unexpected reply must not end the feed for every client
                log.exception("stream %s: read failed", self.key)
                await asyncio.sleep(1.0)
                continue
            for entry in entries:
                self.last_id = entry[0]
                for sub in list(self.subs):
                    sub.push(entry)

    async def stop(self) -> None:
        self._stop_flag[0] = True
        await stop_task(self.task)
        self.task = None


class Hubs:
    def __init__(self, store: AsyncStore, queue_max: int) -> None:
        self.store = store
        self.queue_max = queue_max
        self.hubs: dict[str, StreamHub] = {}

    def get(self, key: str, keep: bool = False) -> StreamHub:
        hub = self.hubs.get(key)
        if hub is None:
            hub = StreamHub(self.store, key, self.queue_max, on_empty=None if keep else self._drop)
            self.hubs[key] = hub
        return hub

    def _drop(self, hub: StreamHub) -> None:
        # Per-camera hubs end with their last client (a hub for each camera ever watched would leak).
        if self.hubs.get(hub.key) is hub:
            del self.hubs[hub.key]
        hub.halt()

    async def close(self) -> None:
        for hub in list(self.hubs.values()):
            await hub.stop()
        self.hubs.clear()


def _after(a: str, b: str) -> bool:
    return parse_id(a) > parse_id(b)


async def _deny(ws: WebSocket, status: int, detail: str) -> None:
    """Refuse the handshake with an HTTP status and a JSON reason (close code 4000+status as a fallback)."""
    try:
        await ws.send_denial_response(JSONResponse({"detail": detail}, status_code=status))
    except Exception:  # server without the denial-response extension
        await ws.close(code=4000 + status, reason=detail[:120])


async def _serve(
    ws: WebSocket,
    key: str,
    kind: str,
    last_id: str | None,
    keep_hub: bool,
    accept: Any = None,
) -> None:
    app = ws.app
    store: AsyncStore = app.state.store
    settings = app.state.settings
    metrics = app.state.api_metrics
    hub = app.state.hubs.get(key, keep=keep_hub)
    sub, hub_from = await hub.subscribe()
    stream_name = "alerts" if kind == "alert" else "states"
    metrics.ws_clients[stream_name] += 1
    try:
        await ws.accept()
        cursor = hub_from if last_id is None else last_id
        await ws.send_text(json.dumps({"type": "hello", "stream": stream_name, "last_id": cursor}))
        payload_field = "a" if kind == "alert" else "s"

        async def send_entry(sid: str, fields: dict[str, bytes]) -> None:
            body = fields[payload_field].decode()
            await ws.send_text(f'{{"type":"{kind}","stream_id":"{sid}","{kind}":{body}}}')
            metrics.ws_messages[stream_name] += 1

        # Catch-up from the client's last id, page by page, up to the current end of the stream.
        if last_id is not None:
            while True:
                page = await store.read_after(key, cursor, count=500)
                for sid, fields in page:
                    if accept is None or accept(fields):
                        await send_entry(sid, fields)
                    cursor = sid
                if len(page) < 500:
                    break
        receiver = asyncio.create_task(ws.receive())
        try:
            while True:
                getter = asyncio.create_task(sub.queue.get())
                done, _ = await asyncio.wait(
                    {getter, receiver}, timeout=settings.ws_heartbeat_s, return_when="FIRST_COMPLETED"
                )
                if receiver in done:
                    getter.cancel()
                    msg = receiver.result()
                    if msg["type"] == "websocket.disconnect":
                        return
                    receiver = asyncio.create_task(ws.receive())  # client messages are ignored
                    continue
                if getter not in done:
                    getter.cancel()
                    await ws.send_text(json.dumps({"type": "heartbeat", "t": time.time(), "last_id": cursor}))
                    continue
                sid, fields = getter.result()
                if sub.overflow:
                    await ws.close(code=1013, reason=f"client too slow; reconnect with last_id={cursor}")
                    return
                if not _after(sid, cursor):
                    continue  # already sent during catch-up
                if accept is None or accept(fields):
                    await send_entry(sid, fields)
                cursor = sid
        finally:
            receiver.cancel()
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        metrics.ws_clients[stream_name] -= 1
        hub.unsubscribe(sub)


def _check_last_id(last_id: str | None) -> str | None:
    if last_id is None or last_id == "":
        return None
    if last_id in ("0", "$"):
        return "0-0" if last_id == "0" else None
    parse_id(last_id)
    return last_id


@router.websocket("/ws/alerts")
async def ws_alerts(ws: WebSocket) -> None:
    """Alerts of all cameras (or ``?cameras=a,b``), resumable with ``?last_id=``; key via header or ``?token=``."""
    p, status, reason = await ws_principal(ws, "viewer")
    if p is None:
        await _deny(ws, status, reason)
        return
    raw = ws.query_params.get("cameras")
    cams = {c.strip() for c in raw.split(",") if c.strip()} if raw else None
    bad = sorted(c for c in cams or () if not CAMERA_ID_RE.match(c))
    if bad:
        await _deny(ws, 422, f"invalid camera id(s) {bad}")
        return
    try:
        last_id = _check_last_id(ws.query_params.get("last_id"))
    except ValueError as err:
        await _deny(ws, 422, str(err))
        return
    accept = None
    if cams is not None:
        wanted = {c.encode() for c in cams}

        def accept(fields: dict[str, bytes]) -> bool:
            return fields.get("cam") in wanted

    store: AsyncStore = ws.app.state.store
    await _serve(ws, store.keys.alerts, "alert", last_id, keep_hub=True, accept=accept)


@router.websocket("/ws/cameras/{cam_id}")
async def ws_camera(ws: WebSocket, cam_id: str) -> None:
    """Per-frame states of one camera, resumable with ``?last_id=``."""
    p, status, reason = await ws_principal(ws, "viewer")
    if p is None:
        await _deny(ws, status, reason)
        return
    store: AsyncStore = ws.app.state.store
    if not CAMERA_ID_RE.match(cam_id):
        await _deny(ws, 422, f"invalid camera id {cam_id!r}")
        return
    if await store.get_camera(cam_id) is None:
        await _deny(ws, 404, f"unknown camera {cam_id!r}")
        return
    try:
        last_id = _check_last_id(ws.query_params.get("last_id"))
    except ValueError as err:
        await _deny(ws, 422, str(err))
        return
    await _serve(ws, store.state_key(cam_id), "state", last_id, keep_hub=False)
