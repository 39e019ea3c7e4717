"""``/metrics`` in the Prometheus text format, and the API's own request counters.

Worker-side counters (frames, drops, per-stage latency, alerts) are written into Redis by the
workers through `service.store` (``P:{cam:ID}:metrics``) and read here at scrape time, so any API
replica reports the same numbers; the request counters are this process's own.
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import PlainTextResponse

from api.auth import require
from service.store import STAGE_BUCKETS, AsyncStore


def _esc(v: str) -> str:
    return v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _labels(**kv: str) -> str:
    return "{" + ",".join(f'{k}="{_esc(str(v))}"' for k, v in kv.items()) + "}" if kv else ""


class ApiMetrics:
    def __init__(self) -> None:
        self.requests: dict[tuple[str, str, int], int] = defaultdict(int)
        self.seconds: dict[tuple[str, str], list[float]] = defaultdict(lambda: [0.0, 0.0])
        self.ws_clients: dict[str, int] = defaultdict(int)
        self.ws_messages: dict[str, int] = defaultdict(int)
        self.started = time.time()

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests[(method, route, status)] += 1
        s = self.seconds[(method, route)]
        s[0] += seconds
        s[1] += 1


class RequestMetricsMiddleware:
    """Pure ASGI (streaming responses such as MJPEG pass straight through)."""

    def __init__(self, app: Any, metrics: ApiMetrics, prefix: str = "/api/v1") -> None:
        self.app = app
        self.metrics = metrics
        self.prefix = prefix

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def send_wrapper(message: dict) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            name = getattr(route, "path", None) or "unmatched"
            # Routes included under a prefix may report their path without it (FastAPI version dependent).
            if (
                name != "unmatched"
                and scope.get("path", "").startswith(self.prefix)
                and not name.startswith(self.prefix)
            ):
                name = self.prefix + name
            self.metrics.observe(scope.get("method", "?"), name, status[0], time.perf_counter() - t0)


class _Out:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.declared: set[str] = set()

    def add(self, name: str, kind: str, help_: str, value: float, **labels: str) -> None:
        if name not in self.declared:
            self.lines += [f"# HELP {name} {help_}", f"# TYPE {name} {kind}"]
            self.declared.add(name)
        self.lines.append(f"{name}{_labels(**labels)} {value:.10g}")

    def raw(self, line: str) -> None:
        self.lines.append(line)


async def render(store: AsyncStore, api: ApiMetrics) -> str:
    out = _Out()
    cams = await store.list_cameras()
    for cam_id, _cfg, version in cams:
        m = await store.metrics(cam_id)
        st = await store.get_status(cam_id)
        out.add(
            "crashcast_frames_total", "counter", "Frames processed by workers", m.get("frames_total", 0), camera=cam_id
        )
        out.add(
            "crashcast_frames_dropped_total",
            "counter",
            "Frames dropped to keep up with a live source",
            m.get("frames_dropped_total", 0),
            camera=cam_id,
        )
        out.add("crashcast_camera_config_version", "gauge", "Camera config version", version, camera=cam_id)
        if st is not None:
            out.add(
                "crashcast_camera_online",
                "gauge",
                "1 when a worker reports the camera live",
                int(st.online),
                camera=cam_id,
            )
            out.add("crashcast_camera_fps", "gauge", "Frames per second processed", st.fps, camera=cam_id)
            if st.frame_age_ms is not None:
                out.add(
                    "crashcast_frame_age_seconds", "gauge", "Capture-to-publish age of the last frame",
                    st.frame_age_ms / 1000.0, camera=cam_id,
                )  # fmt: skip
        for field, v in sorted(m.items()):
            if field.startswith("alerts_total:"):
                out.add(
                    "crashcast_alerts_total", "counter", "Alerts raised", v, camera=cam_id, type=field.split(":", 1)[1]
                )
        stages = sorted({f.split(":")[1] for f in m if f.startswith("stage_seconds_count:")})
        for stage in stages:
            name = "crashcast_stage_seconds"
            if name not in out.declared:
                out.raw(f"# HELP {name} Per-frame latency of each pipeline stage")
                out.raw(f"# TYPE {name} histogram")
                out.declared.add(name)
            cum = 0.0
            for le in [repr(b) for b in STAGE_BUCKETS] + ["+Inf"]:
                cum += m.get(f"stage_seconds_bucket:{stage}:{le}", 0.0)
                out.raw(f"{name}_bucket{_labels(camera=cam_id, stage=stage, le=le)} {cum:.10g}")
            out.raw(f"{name}_sum{_labels(camera=cam_id, stage=stage)} {m.get(f'stage_seconds_sum:{stage}', 0):.10g}")
            out.raw(
                f"{name}_count{_labels(camera=cam_id, stage=stage)} {m.get(f'stage_seconds_count:{stage}', 0):.10g}"
            )
    wm = await store.webhook_metrics()
    for outcome in ("delivered", "retrying", "gave_up", "refused"):
        out.add(
            "crashcast_webhook_deliveries_total", "counter", "Webhook delivery attempts by outcome",
            wm.get(f"deliveries_total:{outcome}", 0), outcome=outcome,
        )  # fmt: skip
    out.add(
        "crashcast_webhook_retry_queue", "gauge", "Webhook deliveries waiting for a retry", await store.retry_count()
    )
    out.add("crashcast_cameras", "gauge", "Configured cameras", len(cams))
    for (method, route, status), n in sorted(api.requests.items()):
        out.add(
            "crashcast_api_requests_total", "counter", "API requests", n, method=method, route=route, status=str(status)
        )
    for (method, route), (total, n) in sorted(api.seconds.items()):
        out.add(
            "crashcast_api_request_seconds_sum", "counter", "Total API request time", total, method=method, route=route
        )
        out.add("crashcast_api_request_seconds_count", "counter", "API requests timed", n, method=method, route=route)
    for stream, n in sorted(api.ws_clients.items()):
        out.add("crashcast_ws_clients", "gauge", "Connected WebSocket clients", n, stream=stream)
    for stream, n in sorted(api.ws_messages.items()):
        out.add("crashcast_ws_messages_total", "counter", "WebSocket messages sent", n, stream=stream)
    out.add(
        "crashcast_api_uptime_seconds", "gauge", "Seconds since this API process started", time.time() - api.started
    )
    return "\n".join(out.lines) + "\n"


router = APIRouter(tags=["health"])


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    summary="Prometheus metrics (frames, drops, per-stage latency, alerts, webhook deliveries, API)",
    dependencies=[Depends(require("viewer"))],
)
async def metrics(request: Request) -> PlainTextResponse:
    text = await render(request.app.state.store, request.app.state.api_metrics)
    return PlainTextResponse(text, media_type="text/plain; version=0.0.4")
