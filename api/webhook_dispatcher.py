"""The webhook dispatcher: reads the global alert stream with a consumer group, POSTs signed alerts.

* Consumer group ``webhooks`` on ``P:{alerts}:all`` (created from the stream's start; each webhook
  only gets alerts after the stream id current when it was registered).  An entry is acked only
  once every matching webhook has either had it delivered or has a retry scheduled in Redis, so a
  dispatcher that dies (or loses Redis) mid-way re-reads it: at least once, never lost.  Entries
  another (dead) API replica read but never acked are taken over with XAUTOCLAIM.
* Failed deliveries (connection error, timeout, non-2xx) are retried with exponential back-off
  (`service.webhooks.backoff_delay`) from a Redis sorted set; a due retry is leased, not removed,
  so a crash during the attempt just lets it come due again.  After ``webhook_max_attempts`` the
  delivery is logged ``gave_up``.
* Every attempt is logged in the webhook's delivery stream (``GET /webhooks/{id}/deliveries``).
* The destination is checked again at every attempt (DNS may have changed since registration);
  redirects are not followed.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import time
import uuid
from typing import Any

import httpx
import redis.exceptions

from service.settings import Settings
from service.store import AsyncStore, parse_id
from service.webhooks import (
    DELIVERY_HEADER,
    Allowlist,
    DeliveryRecord,
    WebhookConfig,
    WebhookURLError,
    backoff_delay,
    check_addresses,
    parse_allowlist,
    parse_webhook_url,
    signature_headers,
)

log = logging.getLogger("crashcast.api.webhooks")
GROUP = "webhooks"
REDIS_ERRORS = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OSError)


async def stop_task(task: asyncio.Task[None] | None, timeout_s: float = 5.0) -> None:
    """Cancel ``task`` and wait for it, re-cancelling should a cancellation get lost."""
    if task is None:
        return
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not task.done() and asyncio.get_running_loop().time() < deadline:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, asyncio.TimeoutError, Exception):
            await asyncio.wait_for(asyncio.shield(task), 0.5)


def envelope(webhook_id: str, stream_id: str, alert_json: str) -> bytes:
    """The POST body: the alert as stored, wrapped with its stream id (compact JSON)."""
    return f'{{"event":"alert","webhook":"{webhook_id}","stream_id":"{stream_id}","alert":{alert_json}}}'.encode()


class WebhookDispatcher:
    def __init__(self, store: AsyncStore, settings: Settings, consumer: str | None = None) -> None:
        self.store = store
        self.settings = settings
        self.consumer = consumer or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.allowlist: Allowlist = parse_allowlist(settings.webhook_allowlist)
        self.http = httpx.AsyncClient(timeout=settings.webhook_timeout_s, follow_redirects=False)
        self.sem = asyncio.Semaphore(32)
        self._webhooks: tuple[float, list[WebhookConfig]] = (0.0, [])
        self._last_autoclaim = 0.0
        self.task: asyncio.Task[None] | None = None
        self.stopping = False

    def start(self) -> None:
        self.task = asyncio.create_task(self.run(), name="webhook-dispatcher")

    async def stop(self) -> None:
        # The flag as well as cancel(): on Python 3.11 a cancellation that lands while redis-py's read
        # timeout fires can be swallowed (turned into a timeout), and the loop would just go on.
        self.stopping = True
        await stop_task(self.task)
        await self.http.aclose()

    async def webhooks(self) -> list[WebhookConfig]:
        at, hooks = self._webhooks
        if time.monotonic() - at > 1.0:
            hooks = await self.store.list_webhooks()
            self._webhooks = (time.monotonic(), hooks)
        return hooks

    async def run(self) -> None:
        delay = 0.1
        group_ready = False
        while not self.stopping:
            try:
                if not group_ready:
                    await self.store.ensure_alert_group(GROUP)
                    group_ready = True
                await self.step()
                delay = 0.1
            except asyncio.CancelledError:
                raise
            except REDIS_ERRORS as err:
                log.warning("webhook dispatcher: Redis unavailable (%s); retrying in %.1f s", err, delay)
                group_ready = False  # a restarted Redis without persistence lost the group
                await asyncio.sleep(delay)
                delay = min(5.0, delay * 2)
            except redis.exceptions.ResponseError as err:
                if "NOGROUP" in str(err):
                    group_ready = False
                else:
                    log.exception("webhook dispatcher: Redis refused a command")
                    await asyncio.sleep(1.0)
            except Exception:
                log.exception("webhook dispatcher: unexpected error")
                await asyncio.sleep(1.0)

    async def step(self) -> None:
        now = time.monotonic()
        if now - self._last_autoclaim > 30.0:
            self._last_autoclaim = now
            await self.store.autoclaim(GROUP, self.consumer, min_idle_ms=60_000)
        # Our own unacked entries first (after a Redis hiccup or a claim), then new ones.
        entries = await self.store.read_group(GROUP, self.consumer, 100, None, pending=True)
        if not entries:
            entries = await self.store.read_group(GROUP, self.consumer, 100, block_ms=250)
        if entries:
            await self.handle(entries)
        await self.process_retries()

    async def handle(self, entries: list[tuple[str, dict[str, bytes]]]) -> None:
        hooks = await self.webhooks()
        jobs = []
        for sid, fields in entries:
            if "a" not in fields:
                continue  # trimmed from the stream before we got to it: nothing left to deliver
            alert_type = fields.get("type", b"").decode()
            cam = fields.get("cam", b"").decode() or None
            body = fields["a"].decode()
            for wh in hooks:
                if wh.matches(alert_type, cam) and parse_id(sid) > parse_id(wh.since_id):
                    jobs.append(self.attempt(wh, sid, body, 1))
        results = await asyncio.gather(*jobs, return_exceptions=True)
        for r in results:
            if isinstance(r, BaseException):
                raise r  # not acked: the entries are read again
        await self.store.ack(GROUP, [sid for sid, _ in entries])

    async def process_retries(self) -> None:
        lease = max(30.0, 3 * self.settings.webhook_timeout_s)
        due = await self.store.claim_retries(time.time(), lease, n=50)
        if not due:
            return
        hooks = {w.id: w for w in await self.webhooks()}
        jobs = []
        for member, payload in due:
            wh = hooks.get(payload["webhook"]) or await self.store.get_webhook(payload["webhook"])
            if wh is None:
                await self.store.finish_retry(member)  # webhook deleted
                continue
            jobs.append(self.attempt(wh, payload["stream_id"], payload["alert"], int(payload["attempt"])))
        for r in await asyncio.gather(*jobs, return_exceptions=True):
            if isinstance(r, BaseException) and not isinstance(r, REDIS_ERRORS):
                log.error("webhook retry failed unexpectedly: %r", r)

    async def _check_destination(self, url: str) -> None:
        host, port = parse_webhook_url(url)
        try:
            infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as err:
            raise WebhookURLError(f"cannot resolve {host!r}: {err}") from None
        check_addresses(host, sorted({str(i[4][0]) for i in infos}), self.allowlist)

    async def attempt(self, wh: WebhookConfig, stream_id: str, alert_json: str, attempt: int) -> None:
        """One delivery attempt; on failure a retry is scheduled (in Redis) before this returns."""
        alert = json.loads(alert_json)
        body = envelope(wh.id, stream_id, alert_json)
        headers = signature_headers(wh.secret, body, str(alert.get("id")), int(alert.get("update", 0)))
        headers[DELIVERY_HEADER] = f"{wh.id}:{stream_id}:{attempt}"
        status: int | None = None
        error: str | None = None
        refused = False
        t0 = time.perf_counter()
        async with self.sem:
            try:
                await self._check_destination(wh.url)
                resp = await self.http.post(wh.url, content=body, headers=headers)
                status = resp.status_code
                if not 200 <= status < 300:
                    error = f"HTTP {status}"
            except WebhookURLError as err:
                error, refused = str(err), True
            except httpx.HTTPError as err:
                error = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        ms = (time.perf_counter() - t0) * 1000.0
        member = f"{wh.id}|{stream_id}"
        rec = dict(stream_id=stream_id, alert_id=str(alert.get("id")), update=int(alert.get("update", 0)))
        rec.update(attempt=attempt, at=time.time(), http_status=status, error=error, duration_ms=round(ms, 2))
        if error is None:
            await self.store.log_delivery(wh.id, DeliveryRecord(**rec, outcome="delivered"))
            await self.store.incr_webhook_metric("deliveries_total:delivered")
            if attempt > 1:
                await self.store.finish_retry(member)
            return
        if attempt >= self.settings.webhook_max_attempts:
            await self.store.log_delivery(wh.id, DeliveryRecord(**rec, outcome="gave_up"))
            await self.store.incr_webhook_metric("deliveries_total:gave_up")
            await self.store.finish_retry(member)
            log.warning("webhook %s: gave up on %s after %d attempts (%s)", wh.id, stream_id, attempt, error)
            return
        due = time.time() + backoff_delay(
            attempt, self.settings.webhook_retry_base_s, self.settings.webhook_retry_max_s
        )
        payload: dict[str, Any] = {
            "webhook": wh.id,
            "stream_id": stream_id,
            "alert": alert_json,
            "attempt": attempt + 1,
        }
        await self.store.schedule_retry(member, payload, due)
        outcome = "refused" if refused else "retrying"
        await self.store.log_delivery(wh.id, DeliveryRecord(**rec, outcome=outcome, next_attempt_at=due))
        await self.store.incr_webhook_metric(f"deliveries_total:{outcome}")
