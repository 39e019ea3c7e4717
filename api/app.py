"""The FastAPI application: `build_app(settings)` and `run_api(settings, host, port)`.

Everything is under ``/api/v1`` (health probes also at the root for load balancers).  The OpenAPI
schema is at ``/api/v1/openapi.json``, the interactive docs at ``/api/v1/docs``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import redis.asyncio as aioredis
import redis.exceptions
from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse

from api import metrics as metrics_mod
from api import routes_alerts, routes_cameras, routes_live, routes_webhooks, ws
from api.auth import Auth
from api.metrics import ApiMetrics, RequestMetricsMiddleware
from api.webhook_dispatcher import WebhookDispatcher
from service.settings import Settings
from service.store import AsyncStore

log = logging.getLogger("crashcast.api")
PREFIX = "/api/v1"
DESCRIPTION = """
Every route is under `/api/v1`.

**Keys.** `Authorization: Bearer KEY` (WebSockets: the same header or `?token=KEY`), keys from
`CRASHCAST_API_KEYS="viewer:K1,operator:K2,admin:K3"` or created by an admin at `POST /keys`.
viewer reads; operator also changes cameras and calibrations; admin also manages webhooks and keys.
With no key configured the API is open (single-machine default). 401 = no/invalid key, 403 = role too low.

**WebSockets** (not listed below, OpenAPI has no WebSocket routes):

* `GET /api/v1/ws/alerts?cameras=a,b&last_id=ID` -- alerts of all (or the named) cameras;
* `GET /api/v1/ws/cameras/{id}?last_id=ID` -- the camera's per-frame states.

Messages: `{"type":"hello","last_id":...}`, then `{"type":"alert","stream_id":...,"alert":{...}}` /
`{"type":"state","stream_id":...,"state":{...}}`, and `{"type":"heartbeat","t":...,"last_id":...}` when idle.
Reconnect with `last_id=<the last stream_id seen>` to get every missed message exactly once
(`last_id=0`: everything retained).  A client too slow to keep up is closed with code 1013; it resumes.

**Webhooks.** POST of `{"event":"alert","webhook":ID,"stream_id":...,"alert":{...}}` with
`X-Crashcast-Timestamp: T` and `X-Crashcast-Signature: v1=hex(HMAC-SHA256(secret, T + "." + body))`;
`Idempotency-Key: <alert id>:<update>`.  Delivered at least once, retried with exponential back-off.

**Errors** are JSON `{"detail": "what was wrong and what was expected"}`: 400 malformed JSON,
413 body too large, 415 not JSON, 422 invalid values (impossible calibration: the reason), 404 unknown,
503 Redis unavailable.
"""
BODY_METHODS = {"POST", "PUT", "PATCH"}


class BodyLimitMiddleware:
    """413 for bodies over ``max_bytes``, whether announced by Content-Length or streamed (chunked)."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def _too_large(self, send: Any, got: int | None) -> None:
        detail = f"request body too large: the limit is {self.max_bytes} bytes" + (f", got {got}" if got else "")
        resp = JSONResponse({"detail": detail}, status_code=413)
        await resp({"type": "http"}, None, send)  # type: ignore[arg-type]

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope.get("method") not in BODY_METHODS:
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = -1
                if length < 0 or length > self.max_bytes:
                    await self._too_large(send, length if length > 0 else None)
                    return
        # Buffer the body (it is small by definition) so a chunked upload cannot exceed the limit.
        chunks: list[bytes] = []
        size = 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(send, None)
                return
            chunks.append(chunk)
            if not msg.get("more_body"):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> dict:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def _redis_client(url: str) -> aioredis.Redis:
    return aioredis.Redis.from_url(
        url, decode_responses=False, socket_connect_timeout=2.0, health_check_interval=10, retry_on_timeout=True
    )


health = APIRouter(tags=["health"])


@health.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@health.get("/readyz", summary="Readiness: Redis is reachable", responses={503: {"description": "Redis unreachable"}})
async def readyz(request: Request) -> JSONResponse:
    try:
        await request.app.state.store.ping()
    except (redis.exceptions.RedisError, OSError) as err:
        return JSONResponse({"status": "unavailable", "redis": f"unreachable: {err}"}, status_code=503)
    return JSONResponse({"status": "ok", "redis": "ok"})


def build_app(settings: Settings, store: AsyncStore | None = None) -> FastAPI:
    """The API on ``settings.redis_url`` (must be set: `run_api` starts an embedded Redis otherwise)."""
    if store is None and not settings.redis_url:
        raise ValueError("build_app needs settings.redis_url (run_api starts an embedded Redis when it is unset)")
    own_store = store is None
    store = store or AsyncStore.from_settings(_redis_client(settings.redis_url or ""), settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if await app.state.auth.is_open():
            log.warning("no API keys configured: the API is OPEN (every caller is admin); set CRASHCAST_API_KEYS")
        dispatcher = None
        if settings.webhook_dispatcher:
            dispatcher = WebhookDispatcher(store, settings)
            dispatcher.start()
        app.state.dispatcher = dispatcher
        try:
            yield
        finally:
            await app.state.hubs.close()
            if dispatcher is not None:
                await dispatcher.stop()
            if own_store:
                await store.client.aclose()

    app = FastAPI(
        title="crashcast",
        version="1.0",
        summary="Traffic-camera safety service: live road-plane measurements, danger maps and crash alerts",
        description=DESCRIPTION,
        openapi_url=f"{PREFIX}/openapi.json",
        docs_url=f"{PREFIX}/docs",
        redoc_url=None,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.store = store
    app.state.auth = Auth(settings.api_keys, store)
    app.state.api_metrics = ApiMetrics()
    app.state.hubs = ws.Hubs(store, settings.ws_queue_max)

    @app.exception_handler(redis.exceptions.ConnectionError)
    @app.exception_handler(redis.exceptions.TimeoutError)
    async def redis_down(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": f"Redis unavailable, retry shortly: {exc}"}, status_code=503)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        raw = exc.errors()
        for e in raw:
            if e.get("type") == "json_invalid":
                loc = e.get("loc", ())
                pos = f" at character {loc[1]}" if len(loc) > 1 else ""
                why = (e.get("ctx") or {}).get("error", "")
                return JSONResponse({"detail": f"malformed JSON body{pos}: {why}"}, status_code=400)
        ctype = request.headers.get("content-type", "")
        if (
            request.method in BODY_METHODS
            and "json" not in ctype
            and any(tuple(e.get("loc", ())) == ("body",) for e in raw)
        ):
            return JSONResponse(
                {
                    "detail": "expected a JSON body with Content-Type: application/json, "
                    f"got {ctype or 'no Content-Type'}"
                },
                status_code=415,
            )
        errors = []
        for e in raw:
            loc = ".".join(str(x) for x in e.get("loc", ()))
            errors.append({"loc": loc, "msg": e.get("msg", ""), "type": e.get("type", "")})
        summary = "; ".join(f"{e['loc']}: {e['msg']}" for e in errors)
        return JSONResponse({"detail": f"invalid request: {summary}", "errors": errors}, status_code=422)

    for router in (
        routes_cameras.router,
        routes_live.router,
        routes_alerts.router,
        routes_webhooks.router,
        routes_webhooks.keys_router,
        metrics_mod.router,
        health,
    ):
        app.include_router(router, prefix=PREFIX)
    app.include_router(ws.router, prefix=PREFIX)
    app.include_router(health)  # /healthz and /readyz at the root too
    try:  # the control-room dashboard (static files) at / and /dashboard/, when installed
        from api.routes_dashboard import dashboard_router

        app.include_router(dashboard_router())
    except (ImportError, FileNotFoundError) as err:
        log.warning("dashboard not served: %s", err)

    origins = [o.strip() for o in settings.cors_origins.split(",") if o.strip()]
    if origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=origins,
            allow_methods=["*"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.api_max_body_bytes)
    app.add_middleware(RequestMetricsMiddleware, metrics=app.state.api_metrics, prefix=PREFIX)
    return app


def run_api(settings: Settings, host: str = "127.0.0.1", port: int = 8000, data_dir: str | None = None) -> None:
    """Serve the API with uvicorn; with no ``redis_url`` an embedded Redis is started (and stopped)."""
    import signal
    import threading

    import uvicorn

    from service.redis_server import redis_for

    def _exit(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    # uvicorn shuts down gracefully on SIGTERM and then re-raises the signal; turning it into
    # SystemExit lets the embedded Redis be stopped (with a save) on the way out.
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _exit) if main else None
    try:
        with redis_for(settings, data_dir) as url:
            app = build_app(settings.model_copy(update={"redis_url": url}))
            uvicorn.run(app, host=host, port=port, log_level=settings.log_level, proxy_headers=False)
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
