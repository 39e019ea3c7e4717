"""Test helpers for the service tests: polling, a uvicorn-served API in a thread, a webhook receiver."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import httpx
import redis

from service.settings import Settings


def wait_until(pred: Callable[[], Any], timeout_s: float = 10.0, what: str = "condition", step: float = 0.02) -> Any:
    """Poll ``pred`` until it returns something truthy (connection errors count as not yet)."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = pred()
        except (redis.ConnectionError, ConnectionError, OSError, httpx.TransportError):
            last = None
        if last:
            return last
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what} (last value {last!r})")


@dataclass
class ApiServer:
    base_url: str
    ws_url: str
    settings: Settings
    server: Any
    thread: threading.Thread

    @property
    def api(self) -> str:
        return self.base_url + "/api/v1"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(5)
        if self.thread.is_alive():  # a connection that will not close must not hold the test up
            self.server.force_exit = True
            self.thread.join(5)


def start_api(settings: Settings) -> ApiServer:
    import uvicorn

    from api.app import build_app

    app = build_app(settings)
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on", ws_ping_interval=None)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    wait_until(lambda: server.started or not thread.is_alive(), 15, "uvicorn to start")
    if not server.started:
        raise RuntimeError("uvicorn did not start")
    port = server.servers[0].sockets[0].getsockname()[1]
    return ApiServer(f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", settings, server, thread)


@dataclass
class Received:
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)


@dataclass
class WebhookReceiver:
    port: int = 0
    status: int = 200
    received: list[Received] = field(default_factory=list)
    httpd: ThreadingHTTPServer | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/hook"

    def start(self) -> WebhookReceiver:
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                status = receiver.status
                if 200 <= status < 300:
                    with receiver.lock:
                        receiver.received.append(Received({k.lower(): v for k, v in self.headers.items()}, body))
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        ThreadingHTTPServer.allow_reuse_address = True
        self.httpd = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self.port = self.httpd.server_address[1]
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        return self

    def stop(self) -> None:
        if self.httpd is not None:
            self.httpd.shutdown()
            self.httpd.server_close()
            self.httpd = None

    def bodies(self) -> list[Any]:
        with self.lock:
            return [r.json() for r in self.received]
