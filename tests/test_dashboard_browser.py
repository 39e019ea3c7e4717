"""The control-room dashboard in a real headless Chromium, against the real API, Redis and uvicorn.

Chromium is driven over the DevTools protocol (a websocket; no browser is downloaded, the system
``chromium`` is used).  The data goes in through `service.store.Store`, as a worker would put it, and
everything is asserted through the page's DOM: cameras and their state, vehicles and gaps (checked
against `service.gaps.pairwise_gaps`), the live frame, the alert feed with camera name and location,
an alert arriving live over ``/ws/alerts``, and no alert lost or repeated across a reload and an
absence from the page.

Set ``CRASHCAST_DASHBOARD_SCREENSHOT=docs/dashboard.png`` to also write the screenshot there.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from _svc import ApiServer

from service.camera_config import CameraConfig, CameraStatus, Location
from service.gaps import pairwise_gaps
from service.schemas import Alert, FrameState, VehicleState
from service.store import Store

VIEWER_KEY = "viewer-key-0123456789"
CAM = "d1-km196"
CAM_NAME = "D1 km 196.5 Brno-south"
LOCATION = Location(lat=49.15502, lon=16.61777, road="D1", direction="towards Praha")


def _chromium() -> str | None:
    for name in (os.environ.get("CRASHCAST_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and (path := shutil.which(name)):
            return path
    return None


CHROMIUM = _chromium()
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="needs a Chromium binary (apt-get install -y chromium, or set CRASHCAST_CHROMIUM)"
)


def test_dashboard_routes_serve_only_the_dashboard_files() -> None:
    import httpx
    from fastapi import FastAPI

    from api.routes_dashboard import DASHBOARD_DIR, dashboard_router

    app = FastAPI()
    app.include_router(dashboard_router())

    async def check() -> None:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://dash") as client:
            r = await client.get("/")
            assert r.status_code == 307 and r.headers["location"] == "/dashboard/"
            assert (await client.get("/dashboard")).headers["location"] == "/dashboard/"
            for path, ctype, name in [
                ("/dashboard/", "text/html", "index.html"),
                ("/dashboard/app.js", "text/javascript", "app.js"),
                ("/dashboard/style.css", "text/css", "style.css"),
            ]:
                r = await client.get(path)
                assert r.status_code == 200 and r.headers["content-type"].startswith(ctype), path
                assert r.content == (DASHBOARD_DIR / name).read_bytes()
                # Same-origin only: no CDN, no external fonts, no inline script.
                csp = r.headers["content-security-policy"]
                assert "script-src 'self'" in csp and "connect-src 'self'" in csp
                assert r.headers["x-content-type-options"] == "nosniff"
            html = (await client.get("/dashboard/")).text
            assert "http://" not in html and "https://" not in html and "<script>" not in html
            for path in ("/dashboard/nope.js", "/dashboard/..%2Froutes_dashboard.py", "/dashboard/%2E%2E%2Fapp.py"):
                assert (await client.get(path)).status_code == 404, path
            assert "app.js" in (await client.get("/dashboard/nope.js")).json()["detail"]

    asyncio.run(check())


# ---------------------------------------------------------------------------- a minimal DevTools client
class Browser:
    """One headless Chromium with one page, spoken to over the DevTools protocol."""

    def __init__(self, profile: Path) -> None:
        self.profile = profile
        self.proc: subprocess.Popen[bytes] | None = None
        self.ws: Any = None
        self.next_id = 0
        self.pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self.events: list[dict[str, Any]] = []
        self.reader: asyncio.Task[None] | None = None

    async def start(self) -> Browser:
        import websockets

        assert CHROMIUM is not None
        args = [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            "--mute-audio",
            "--window-size=1280,800",
            "--remote-debugging-port=0",
            f"--user-data-dir={self.profile}",
            "about:blank",
        ]
        self.log = (self.profile.parent / "chromium.log").open("wb")
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.exists() and len(port_file.read_text().splitlines()) >= 2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"chromium did not start (exit {self.proc.poll()}); see {self.log.name}")
            await asyncio.sleep(0.05)
        port = int(port_file.read_text().splitlines()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
        self.ws = await websockets.connect(pages[0]["webSocketDebuggerUrl"], max_size=None)
        self.reader = asyncio.create_task(self._read())
        for domain in ("Page", "Runtime"):
            await self.send(f"{domain}.enable")
        await self.send("Emulation.setDeviceMetricsOverride", width=1280, height=800, deviceScaleFactor=1, mobile=False)
        return self

    async def _read(self) -> None:
        async for raw in self.ws:
            msg = json.loads(raw)
            fut = self.pending.pop(msg["id"], None) if "id" in msg else None
            if fut is not None and not fut.done():
                fut.set_result(msg)
            elif "method" in msg:
                self.events.append(msg)

    async def send(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self.pending[self.next_id] = fut
        await self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        msg = await asyncio.wait_for(fut, 20)
        if "error" in msg:
            raise AssertionError(f"DevTools {method} failed: {msg['error']}")
        return msg["result"]

    async def js(self, expr: str) -> Any:
        r = await self.send("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise AssertionError(f"page script {expr!r} threw: {r['exceptionDetails']}")
        return r["result"].get("value")

    async def wait(self, expr: str, what: str, timeout_s: float = 15.0) -> Any:
        """Poll a JS expression until it is truthy; on time-out say what was awaited and what the page showed."""
        deadline = time.monotonic() + timeout_s
        last: Any = None
        while time.monotonic() < deadline:
            with contextlib.suppress(AssertionError):  # the page may be mid-navigation
                # An element comes back as {} (falsy here): count it as found.
                last = await self.js(f"(() => {{ const v = ({expr}); return v instanceof Element ? true : v; }})()")
                if last:
                    return last
            await asyncio.sleep(0.1)
        body = await self.js("document.body ? document.body.innerText.slice(0, 3000) : ''")
        raise AssertionError(
            f"timed out after {timeout_s} s waiting for {what} (last value {last!r}); "
            f"page errors {self.errors()}; page text:\n{body}"
        )

    async def _loaded(self, start: Callable[[], Any], what: str) -> None:
        """Run ``start`` (a navigation) and wait for the load event of the new document, not the old one's."""
        mark = len(self.events)
        await start()
        deadline = time.monotonic() + 20
        while not any(e["method"] == "Page.loadEventFired" for e in self.events[mark:]):
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what} to load")
            await asyncio.sleep(0.05)

    async def goto(self, url: str) -> None:
        await self._loaded(lambda: self.send("Page.navigate", url=url), url)

    async def reload(self) -> None:
        await self._loaded(lambda: self.send("Page.reload"), "the reload")

    def errors(self) -> list[str]:
        out = []
        for e in self.events:
            if e["method"] == "Runtime.exceptionThrown":
                d = e["params"]["exceptionDetails"]
                out.append(str(d.get("exception", {}).get("description") or d.get("text")))
            elif e["method"] == "Runtime.consoleAPICalled" and e["params"].get("type") == "error":
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in e["params"]["args"]))
        return out

    async def close(self) -> None:
        with contextlib.suppress(Exception):
            await self.send("Browser.close")
        if self.ws is not None:
            with contextlib.suppress(Exception):
                await self.ws.close()
        if self.reader is not None:
            self.reader.cancel()
        if self.proc is not None:
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


# ---------------------------------------------------------------------------- the scene a worker would publish
def vehicle(
    vid: int, cls: str, x: float, y: float, length: float, width: float, speed: float, settled: bool | None = None
) -> VehicleState:
    fp = [(x - length / 2, y - width / 2), (x + length / 2, y - width / 2), (x + length / 2, y + width / 2),
          (x - length / 2, y + width / 2)]  # fmt: skip
    v = speed / 3.6
    return VehicleState(
        id=vid, cls=cls, x_m=x, y_m=y, speed_kmh=speed, footprint_m=fp, image_box=(100, 100, 160, 140),
        pred={"0.5": (x + 0.5 * v, y), "1.0": (x + v, y), "2.0": (x + 2 * v, y)}, speed_settled=settled,
    )  # fmt: skip


def crash_alert(aid: str, kind: str, vehicles: list[int], update: int = 0) -> Alert:
    return Alert(
        id=aid, type=kind, frame=1200 + update, t=48.0 + update, vehicles=vehicles, location_m=(21.0, 1.5),
        severity=0.92, measures={"ttc_s": 0.8, "closing_speed_kmh": 41.0}, update=update,
    )  # fmt: skip


def rows_js(selector: str, attrs: list[str]) -> str:
    fields = ", ".join(f"{a!r}: e.getAttribute({a!r})" for a in attrs)
    return f"[...document.querySelectorAll({selector!r})].map(e => ({{{fields}, text: e.innerText}}))"


def _ensure_dashboard(srv: ApiServer) -> None:
    """Serve the dashboard from the running app if the app factory does not include it (yet)."""
    from api.routes_dashboard import dashboard_router

    app = srv.server.config.app
    if not any(getattr(r, "path", None) == "/dashboard/" for r in app.routes):
        app.include_router(dashboard_router())


@needs_chromium
def test_dashboard_shows_cameras_vehicles_and_alerts_live_and_once(
    api_server: Callable[..., ApiServer], store: Store, tmp_path: Path
) -> None:
    # Long TTLs so nothing the test published expires or goes stale on a slow CI machine.
    srv = api_server(api_keys=f"viewer:{VIEWER_KEY}", status_stale_s=600, latest_ttl_s=600)
    _ensure_dashboard(srv)

    store.put_camera(CAM, CameraConfig(source="rtsp://127.0.0.1:8554/d1", name=CAM_NAME, location=LOCATION))
    store.put_camera("r52-km3", CameraConfig(source="rtsp://127.0.0.1:8554/r52", name="R52 km 3 Rajhrad"))
    now = time.time()
    store.put_status(
        CAM, CameraStatus(online=True, fps=24.8, frames=5000, dropped_frames=7, last_frame_at=now, frame_age_ms=42)
    )
    frame = np.full((360, 640, 3), 40, np.uint8)
    cv2.rectangle(frame, (100, 100), (160, 140), (0, 255, 0), 2)
    store.put_frame_jpeg(CAM, cv2.imencode(".jpg", frame)[1].tobytes(), now)
    cars = [
        vehicle(7, "car", 10.0, 1.75, 4.4, 1.8, 88.0),
        vehicle(9, "truck", 22.0, 1.75, 12.0, 2.5, 81.0),
        vehicle(12, "car", 14.0, -1.75, 4.6, 1.9, 97.0),
    ]
    store.publish_state(CAM, FrameState(frame=1200, t=48.0, vehicles=cars, camera=CAM, captured_at=now))
    store.put_danger_map(CAM, {"origin_m": [0.0, -4.0], "cell_m": 0.5, "shape": [2, 3], "danger": [[0, 0.4, 0.9]] * 2})
    sid1 = store.publish_alert(CAM, crash_alert("inc-1", "crash_predicted", [7, 9]))

    # The nearest-neighbour gaps the page must show, from the domain's own gap function.
    g = pairwise_gaps(np.asarray([c.footprint_m for c in cars]))
    np.fill_diagonal(g, np.inf)
    ids = [c.id for c in cars]
    want_gap = {ids[i]: f"{g[i].min():.1f} m to {ids[int(np.argmin(g[i]))]}" for i in range(len(ids))}

    shot_env = os.environ.get("CRASHCAST_DASHBOARD_SCREENSHOT")
    shot_path = tmp_path / "dashboard.png"

    async def scenario() -> None:
        profile = Path(tempfile.mkdtemp(prefix="chromium-", dir=tmp_path))
        b = await Browser(profile).start()
        try:
            # A wrong key in the URL: refused, the login form asks for one; the key leaves the address bar.
            await b.goto(f"{srv.base_url}/#token=wrong-key-000000")
            await b.wait("!document.getElementById('login').hidden", "the login form")
            assert "refused" in await b.js("document.getElementById('login-msg').textContent")
            assert await b.js("location.pathname + location.hash") == "/dashboard/"
            await b.js(
                f"document.getElementById('login-key').value = {VIEWER_KEY!r};"
                "document.getElementById('login-form').requestSubmit(); true"
            )
            await b.wait("document.getElementById('login').hidden", "the login form to close")

            # Cameras: online with fps and dropped frames; the one without a worker offline.
            cam = f"document.querySelector('li[data-camera=\"{CAM}\"]')"
            await b.wait(f"{cam} && {cam}.innerText.includes('24.8 fps')", "the camera's status")
            text = await b.js(f"{cam}.innerText")
            assert CAM_NAME in text and "online" in text.lower() and "7 dropped" in text and "D1" in text
            other = await b.wait("document.querySelector('li[data-camera=\"r52-km3\"]')?.innerText", "camera 2")
            assert "offline" in other.lower()
            assert await b.js(f"{cam}.querySelector('button').getAttribute('aria-pressed')") == "true"

            # Vehicles of the latest frame, with the gaps to their nearest neighbours.
            await b.wait("document.querySelectorAll('#vehicle-rows tr').length === 3", "three vehicle rows")
            rows = await b.js(rows_js("#vehicle-rows tr", ["data-vehicle"]))
            got = {int(r["data-vehicle"]): r["text"].split("\t") for r in rows}
            assert set(got) == {7, 9, 12}
            for c in cars:
                cells = got[c.id]
                assert cells[1] == c.cls and cells[2] == f"{c.speed_kmh:.0f}", cells
                assert cells[3] == f"{c.x_m:.1f}" and cells[4] == f"{c.y_m:.1f}", cells
                assert cells[5] == want_gap[c.id], (cells, want_gap)
            # The canvas is drawn on the next animation frame, a moment after the table.
            await b.wait("document.getElementById('bev').dataset.vehicles === '3'", "3 vehicles on the road plane")
            assert "closest gap" in await b.js("document.getElementById('bev').getAttribute('aria-label')")
            await b.wait("document.getElementById('frame').naturalWidth === 640", "the live frame (640 px wide)")
            # The MJPEG stream (read with the key in a header) follows the worker's next frame.
            assert await b.js("document.getElementById('frame').dataset.source") == "mjpeg"
            store.put_frame_jpeg(CAM, cv2.imencode(".jpg", cv2.resize(frame, (320, 180)))[1].tobytes(), time.time())
            await b.wait("document.getElementById('frame').naturalWidth === 320", "the next frame (320 px wide)")
            store.put_frame_jpeg(CAM, cv2.imencode(".jpg", frame)[1].tobytes(), time.time())
            await b.wait("document.getElementById('danger').naturalWidth > 0", "the danger-map image")

            # The alert: camera name and location, and the crash banner.
            row1 = "document.querySelector('#alert-list li[data-alert-id=\"inc-1\"]')"
            await b.wait(row1, "the first alert")
            # Published before the page opened: read once over REST, then the socket resumes after it.
            assert await b.js(f"{row1}.dataset.streamId") == sid1 and await b.js(f"{row1}.dataset.via") == "rest"
            text = await b.js(f"{row1}.innerText")
            for part in (CAM_NAME, "D1, towards Praha", "49.15502, 16.61777", "Crash predicted", "vehicles 7, 9"):
                assert part in text, (part, text)
            banner = await b.wait(
                "!document.getElementById('banner').hidden && document.getElementById('banner').innerText",
                "the crash banner",
            )
            assert "CRASH PREDICTED" in banner and CAM_NAME in banner and "49.15502" in banner

            # A second alert while the page is open arrives over the WebSocket.
            await b.wait("document.getElementById('conn-alerts').dataset.state === 'open'", "the alert socket")
            sid2 = store.publish_alert(CAM, crash_alert("inc-2", "crash_detected", [9, 12]))
            row2 = "document.querySelector('#alert-list li[data-alert-id=\"inc-2\"]')"
            await b.wait(row2, "the second alert, live")
            assert await b.js(f"{row2}.dataset.via") == "ws" and await b.js(f"{row2}.dataset.streamId") == sid2
            assert "CRASH DETECTED" in await b.js("document.getElementById('banner').innerText")

            # A new frame over /ws/cameras/{id}: the table follows it.
            await b.wait("document.getElementById('conn-camera').dataset.state === 'open'", "the camera socket")
            faster = [vehicle(7, "car", 12.0, 1.75, 4.4, 1.8, 91.0), *cars[1:]]
            store.publish_state(CAM, FrameState(frame=1201, t=48.04, vehicles=faster, camera=CAM, captured_at=now))
            await b.wait(
                "document.querySelector('#vehicle-rows tr[data-vehicle=\"7\"]').innerText.includes('91')",
                "the live state of frame 1201",
            )
            # A vehicle whose track has just begun: its speed is the filter's first guess, shown as unsettled.
            young = vehicle(15, "car", 40.0, -1.75, 4.5, 1.8, 412.0, settled=False)
            store.publish_state(
                CAM, FrameState(frame=1202, t=48.08, vehicles=[*faster, young], camera=CAM, captured_at=now)
            )
            row15 = "document.querySelector('#vehicle-rows tr[data-vehicle=\"15\"]')"
            await b.wait(row15, "the young track's row")
            cells = (await b.js(f"{row15}.innerText")).split("\t")
            assert cells[2] == "…" and "412" not in cells, cells
            assert "settling" in await b.js(f"{row15}.cells[2].title")
            assert (await b.js("document.querySelector('#vehicle-rows tr[data-vehicle=\"7\"]').innerText")).split("\t")[
                2
            ] == "91"
            await asyncio.sleep(0.3)  # let the canvas and the frame settle for the picture
            shot = await b.send("Page.captureScreenshot", format="png")
            shot_path.write_bytes(base64.b64decode(shot["data"]))

            # Acknowledge the first: out of the banner, still in the feed.
            await b.js(f"{row1}.querySelector('button.ack').click(); true")
            await b.wait(f"{row1}.querySelector('button.ack').getAttribute('aria-pressed') === 'true'", "the ack")
            banner = await b.js("document.getElementById('banner').innerText")
            assert "CRASH PREDICTED" not in banner and "CRASH DETECTED" in banner

            # Reload: the same two alerts, each once, the acknowledgement kept.
            await b.reload()
            await b.wait("document.getElementById('conn-alerts').dataset.state === 'open'", "the socket again")
            await asyncio.sleep(0.5)  # anything the server would (wrongly) replay arrives within this
            feed = await b.js(rows_js("#alert-list li", ["data-alert-id", "data-stream-id"]))
            assert [(r["data-alert-id"], r["data-stream-id"]) for r in feed] == [("inc-2", sid2), ("inc-1", sid1)]
            assert await b.js(f"{row1}.querySelector('button.ack').disabled") is True
            assert await b.js("window.crashcast.state.alerts.size") == 2

            # Away from the page while alerts come (an update of inc-2 and a new one): back, each once.
            await b.goto("about:blank")
            sid2b = store.publish_alert(CAM, crash_alert("inc-2", "crash_detected", [9, 12], update=1))
            sid3 = store.publish_alert(
                CAM,
                Alert(
                    id="inc-3", type="speeding", frame=1300, t=52.0, vehicles=[12], location_m=(30.0, -1.75),
                    severity=0.3, measures={"speed_kmh": 142.0},
                ),
            )  # fmt: skip
            await b.goto(f"{srv.base_url}/dashboard/")
            await b.wait("document.querySelector('#alert-list li[data-alert-id=\"inc-3\"]')", "the missed alert")
            await asyncio.sleep(0.5)
            seen = await b.js("[...window.crashcast.state.alerts.values()].map(e => [e.sid, e.via])")
            assert sorted(s for s, _ in seen) == sorted([sid1, sid2, sid2b, sid3])
            assert dict(seen)[sid3] == "ws" and dict(seen)[sid2b] == "ws"  # resumed from the last id, not re-read
            feed = await b.js(rows_js("#alert-list li", ["data-alert-id", "data-stream-id"]))
            assert [(r["data-alert-id"], r["data-stream-id"]) for r in feed] == [
                ("inc-3", sid3), ("inc-2", sid2b), ("inc-1", sid1)
            ]  # fmt: skip
            assert "2 updates" in feed[1]["text"]
            assert b.errors() == []
        finally:
            await b.close()

    asyncio.run(asyncio.wait_for(scenario(), 90))

    img = cv2.imread(str(shot_path))
    assert img is not None and img.shape[:2] == (800, 1280)
    if shot_env:
        Path(shot_env).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot_path, shot_env)
