"""Service figures: frame-to-alert latency, live-state GET throughput, WebSocket fan-out, Redis memory.

    python bench/service.py [--seconds 5] [--clients 200] [--alerts 50] [--concurrency 32] [--latency-s 40]

Runs a real embedded Redis and the real API as its own process (``crashcast api``), and loads it
with real HTTP and WebSocket clients from this process:

* ``GET /api/v1/cameras/{id}/vehicles`` throughput (requests/s, latency p50/p99) with a frame of
  20 vehicles;
* WebSocket fan-out: ``--clients`` dashboards on ``/ws/alerts``, ``--alerts`` alerts published
  through the store (as a worker does); latency from ``publish_alert`` returning to each client
  receiving it (p50/p99 over all deliveries), and whether every client got every alert once;
* frame-to-alert latency: a synthetic crash scene (``rear_end`` with traffic, rendered once into a temp
  folder) served as a live HTTP MJPEG camera on 127.0.0.1 at 25 fps, a real worker process
  (``crashcast worker``, real pipeline, motion detector) reading it, and a WebSocket client on
  ``/ws/alerts``: from the frame's arrival at the worker (``captured_at`` of the frame the alert was
  raised on, read back from the camera's state stream) to the client receiving the alert (p50/p99
  over every alert the pipeline raised, and over the crash alerts alone; target p99 < 150 ms);
* Redis memory of one camera at the default stream bounds (its state stream full), and per alert,
  turned into memory per camera-hour at 25 fps (the streams are bounded: what an hour writes vs what
  is kept).

All processes share this machine's cores: on a loaded machine the latency, throughput and fan-out
figures are CPU-bound (the per-request / per-message CPU costs printed alongside are not); the
memory figures are not CPU-bound.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import redis

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]

from service.camera_config import CameraConfig  # noqa: E402
from service.redis_server import EmbeddedRedis, free_port  # noqa: E402
from service.schemas import Alert, FrameState, VehicleState  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.store import Store, parse_id  # noqa: E402

LATENCY_SCENE = {"seed": 1, "duration": 8.0, "width": 960, "height": 540}  # rear_end with traffic: ~2 alerts/s
CRASH_TYPES = ("crash_detected", "crash_predicted")


def frame_state(frame: int, n: int = 20) -> FrameState:
    vs = []
    for i in range(n):
        x, y = 5.0 + 7.5 * i, 1.75 + 3.5 * (i % 3)
        vs.append(
            VehicleState(
                id=i, cls="car", x_m=x, y_m=y, speed_kmh=80.0 + i,
                footprint_m=[(x - 2.2, y - 0.9), (x + 2.2, y - 0.9), (x + 2.2, y + 0.9), (x - 2.2, y + 0.9)],
                image_box=(100.0 + i, 200.0, 180.0 + i, 260.0),
                pred={"0.12": (x + 2.7, y), "0.5": (x + 11.1, y), "1.0": (x + 22.2, y)},
                heading_deg=0.0, accel_mps2=0.1,
            )
        )  # fmt: skip
    return FrameState(frame=frame, t=frame / 25.0, vehicles=vs, camera="c1", captured_at=time.time())


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc): the server's own cost, whatever the machine's load."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def start_api(redis_url: str) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {**os.environ, "CRASHCAST_REDIS_URL": redis_url, "CRASHCAST_LOG_LEVEL": "warning"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "crashcast", "api", "--port", str(port)], env=env, cwd=ROOT,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}/api/v1"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("the API did not start")


async def get_throughput(base: str, seconds: float, concurrency: int) -> dict[str, float]:
    lat: list[float] = []
    errors = 0
    stop_at = time.perf_counter() + seconds
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=10) as c:

        async def one() -> None:
            nonlocal errors
            while time.perf_counter() < stop_at:
                t0 = time.perf_counter()
                r = await c.get("/cameras/c1/vehicles")
                if r.status_code != 200:
                    errors += 1
                lat.append(time.perf_counter() - t0)

        t0 = time.perf_counter()
        await asyncio.gather(*(one() for _ in range(concurrency)))
        took = time.perf_counter() - t0
    return {"rps": len(lat) / took, "p50_ms": pct(lat, 50) * 1e3, "p99_ms": pct(lat, 99) * 1e3, "errors": errors}


async def ws_fanout(base: str, store: Store, clients: int, alerts: int) -> dict[str, float]:
    from websockets.asyncio.client import connect

    ws_url = base.replace("http://", "ws://") + "/ws/alerts"
    sent_at: dict[str, float] = {}
    lat: list[float] = []
    counts = [0] * clients
    dups = 0
    done = asyncio.Event()

    async def client(k: int, ready: asyncio.Event) -> None:
        nonlocal dups
        seen: set[str] = set()
        async with connect(ws_url, max_size=None, open_timeout=30) as ws:
            json.loads(await ws.recv())
            ready.set()
            while counts[k] < alerts:
                m = json.loads(await ws.recv())
                if m["type"] != "alert":
                    continue
                now = time.perf_counter()
                sid = m["stream_id"]
                if sid in seen:
                    dups += 1
                    continue
                seen.add(sid)
                counts[k] += 1
                # publish_alert returns after both XADDs; the client may even see it a hair earlier
                lat.append(max(0.0, now - sent_at.get(sid, now)))
        if all(c >= alerts for c in counts):
            done.set()

    readies = [asyncio.Event() for _ in range(clients)]
    tasks = []
    for k in range(clients):  # connect in small waves: a burst of 200 handshakes is not what we measure
        tasks.append(asyncio.create_task(client(k, readies[k])))
        if k % 20 == 19:
            await asyncio.gather(*(r.wait() for r in readies[k - 19 : k + 1]))
    await asyncio.gather(*(r.wait() for r in readies))
    loop = asyncio.get_running_loop()
    t0 = time.perf_counter()
    for i in range(alerts):
        a = Alert(id=f"b{i}", type="conflict", frame=i, t=i / 25, vehicles=[1, 2], location_m=(10.0, 1.0), severity=0.7)
        # publish from a thread as a worker process would (blocking client), stamping the time it returned
        sid = await loop.run_in_executor(None, store.publish_alert, "c1", a)
        sent_at.setdefault(sid, time.perf_counter())
        await asyncio.sleep(0.02)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(done.wait(), 60)
    took = time.perf_counter() - t0
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    delivered = sum(counts)
    return {
        "clients": clients,
        "alerts": alerts,
        "delivered": delivered,
        "expected": clients * alerts,
        "duplicates": dups,
        "p50_ms": pct(lat, 50) * 1e3,
        "p99_ms": pct(lat, 99) * 1e3,
        "msgs_per_s": delivered / took,
    }


# ---- frame -> alert latency through a live camera, a worker process and a WebSocket client ----


class VideoMjpegCamera:
    """A video file as a live HTTP MJPEG camera on 127.0.0.1: its frames, looping, at ``fps``."""

    def __init__(self, video: Path, fps: float = 25.0) -> None:
        cap = cv2.VideoCapture(str(video))
        self.jpegs: list[bytes] = []
        while True:
            ok, img = cap.read()
            if not ok:
                break
            self.jpegs.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
        cap.release()
        if not self.jpegs:
            raise RuntimeError(f"no frames in {video}")
        self.fps = fps
        self.port = free_port()
        self.alive = threading.Event()
        self.server: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/stream.mjpg"

    def start(self) -> VideoMjpegCamera:
        cam = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's name)
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                k, next_t = 0, time.monotonic()
                while cam.alive.is_set():
                    body = cam.jpegs[k % len(cam.jpegs)]
                    head = b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(body)
                    try:
                        self.wfile.write(head + body + b"\r\n")
                        self.wfile.flush()
                    except OSError:
                        return
                    k += 1
                    next_t += 1.0 / cam.fps
                    time.sleep(max(0.0, next_t - time.monotonic()))

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self.server.daemon_threads = True
        self.alive.set()
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        return self

    def stop(self) -> None:
        self.alive.clear()
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()


def render_latency_scene(out: Path) -> Path:
    from service.synth.render import render_scene
    from service.synth.scenes import make_scene

    render_scene(make_scene("rear_end", **LATENCY_SCENE), out, progress=False)
    return out


async def collect_alerts(ws_url: str, on_ready: Any, seconds: float) -> list[tuple[float, str, dict[str, Any]]]:
    """(receive unix time, stream id, alert) for every alert the WebSocket delivers within ``seconds``."""
    from websockets.asyncio.client import connect

    got: list[tuple[float, str, dict[str, Any]]] = []
    async with connect(ws_url, max_size=None, open_timeout=30) as ws:
        json.loads(await ws.recv())  # hello
        await asyncio.get_running_loop().run_in_executor(None, on_ready)
        stop_at = time.monotonic() + seconds
        while (left := stop_at - time.monotonic()) > 0:
            try:
                raw = await asyncio.wait_for(ws.recv(), left)
            except TimeoutError:
                break
            now = time.time()
            msg = json.loads(raw)
            if msg["type"] == "alert":
                got.append((now, msg["stream_id"], msg["alert"]))
    return got


def frame_to_alert_latency(base: str, redis_url: str, store: Store, scene: Path, seconds: float) -> dict[str, Any]:
    cal = json.loads((scene / "calibration.json").read_text())
    camera = VideoMjpegCamera(scene / "video.mp4").start()
    env = {**os.environ, "CRASHCAST_REDIS_URL": redis_url, "CRASHCAST_LOG_LEVEL": "warning"}
    env.pop("CRASHCAST_DETECTOR", None)
    worker = subprocess.Popen(
        [sys.executable, "-m", "crashcast", "worker", "--id", "bench-worker", "--lease-ttl", "3", "--cv-threads", "1"],
        env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    cam = "live"
    status: dict[str, Any] = {}
    try:

        def add_camera() -> None:
            body = {
                "source": camera.url, "name": "Bench live camera", "location": {"road": "B1", "direction": "N"},
                "calibration": {k: cal[k] for k in ("vp1", "vp2", "pp", "scale")}, "speed_limit_kmh": 110,
            }  # fmt: skip
            httpx.put(f"{base}/cameras/{cam}", json=body, timeout=10).raise_for_status()

        ws_url = base.replace("http://", "ws://") + f"/ws/alerts?cameras={cam}"
        c0 = time.monotonic()
        got = asyncio.run(collect_alerts(ws_url, add_camera, seconds))
        took = time.monotonic() - c0
        status = httpx.get(f"{base}/cameras/{cam}/status", timeout=10).json()
        client = store.client
        latest_b = sum(
            client.memory_usage(store.keys.cam(cam, w), samples=0) or 0 for w in ("latest", "danger", "frame")
        )
    finally:
        worker.terminate()
        try:
            worker.wait(20)
        except subprocess.TimeoutExpired:
            worker.kill()
            worker.wait()
        camera.stop()
    # The capture time of every frame the worker published (its state stream; bounded, ~2 min at 25 fps).
    captured: dict[int, float] = {}
    last = "0-0"
    while batch := store.read_after(store.state_key(cam), last, 1000):
        for sid, fields in batch:
            st = Store.decode_state(fields)
            if st.captured_at is not None:
                captured[st.frame] = st.captured_at
            last = sid
    lat = [(recv, sid, captured[a["frame"]], a["type"]) for recv, sid, a in got if a["frame"] in captured]
    all_ms = [(recv - cap) * 1e3 for recv, _, cap, _ in lat]
    crash_ms = [(recv - cap) * 1e3 for recv, _, cap, kind in lat if kind in CRASH_TYPES]
    # The alert's stream id is Redis's clock (same machine) when the worker XADDed it: the split between
    # the worker (decode, pipeline, publish) and the delivery (Redis -> API -> WebSocket).
    in_redis_ms = [parse_id(sid)[0] - cap * 1e3 for _, sid, cap, _ in lat]
    delivery_ms = [recv * 1e3 - parse_id(sid)[0] for recv, sid, _, _ in lat]
    return {
        "alerts": len(got),
        "matched": len(lat),
        "crash_alerts": len(crash_ms),
        "p50_ms": pct(all_ms, 50),
        "p99_ms": pct(all_ms, 99),
        "max_ms": max(all_ms) if all_ms else float("nan"),
        "crash_p50_ms": pct(crash_ms, 50),
        "crash_p99_ms": pct(crash_ms, 99),
        "worker_p50_ms": pct(in_redis_ms, 50),
        "worker_p99_ms": pct(in_redis_ms, 99),
        "delivery_p50_ms": pct(delivery_ms, 50),
        "delivery_p99_ms": pct(delivery_ms, 99),
        "alerts_per_s": len(got) / took if took > 0 else 0.0,
        "fps": status.get("fps"),
        "frames": status.get("frames"),
        "dropped": status.get("dropped_frames"),
        "frame_age_ms": status.get("frame_age_ms"),
        "latest_keys_bytes": latest_b,
    }


def memory_per_camera(client: redis.Redis, store: Store) -> dict[str, float]:
    settings = Settings()
    for i in range(settings.state_stream_maxlen + 200):
        store.publish_state("mem", frame_state(i))
    key = store.keys.cam("mem", "states")
    stream_b = client.memory_usage(key, samples=0) or 0
    before = client.memory_usage(store.keys.alerts, samples=0) or 0
    for i in range(1000):
        a = Alert(id=f"m{i}", type="conflict", frame=i, t=i, vehicles=[1, 2], location_m=(1.0, 2.0), severity=0.5)
        store.publish_alert("mem", a)
    after = client.memory_usage(store.keys.alerts, samples=0) or 0
    cam_alerts = client.memory_usage(store.keys.cam("mem", "alerts"), samples=0) or 0
    entries = client.xlen(key)
    return {
        "state_entries": entries,
        "state_stream_mib": stream_b / 2**20,
        "bytes_per_state": stream_b / max(1, entries),
        "bytes_per_alert": (after - before + cam_alerts) / 1000.0,
    }


def per_camera_hour(m: dict[str, float], alerts_per_s: float, latest_b: float, fps: float = 25.0) -> dict[str, float]:
    """Redis memory of one camera after an hour at ``fps``, with the default stream bounds.

    The state stream keeps ``state_stream_maxlen`` entries whatever the duration; alerts grow with
    the camera's alert rate until ``alert_stream_maxlen`` (the global fan-in stream holds a copy,
    bounded for all cameras together by ``global_alert_stream_maxlen``).
    """
    st = Settings()
    frames_h = fps * 3600
    alerts_h = alerts_per_s * 3600
    kept_states = min(frames_h, st.state_stream_maxlen)
    kept_alerts = min(alerts_h, st.alert_stream_maxlen)
    return {
        "frames_h": frames_h,
        "written_states_mib": frames_h * m["bytes_per_state"] / 2**20,
        "kept_states_mib": kept_states * m["bytes_per_state"] / 2**20,
        "alerts_h": alerts_h,
        "kept_alerts": kept_alerts,
        "kept_alerts_mib": kept_alerts * m["bytes_per_alert"] / 2**20,
        "latest_mib": latest_b / 2**20,
        "total_mib": (kept_states * m["bytes_per_state"] + kept_alerts * m["bytes_per_alert"] + latest_b) / 2**20,
        "cap_mib": (st.state_stream_maxlen * m["bytes_per_state"] + st.alert_stream_maxlen * m["bytes_per_alert"]
                    + latest_b) / 2**20,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--clients", type=int, default=200)
    ap.add_argument("--alerts", type=int, default=50)
    ap.add_argument("--latency-s", type=float, default=40.0, help="seconds of live crash video for the latency")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, EmbeddedRedis(Path(tmp) / "redis") as srv:
        client = redis.Redis.from_url(srv.url)
        store = Store(client)
        store.put_camera("c1", CameraConfig(source="bench.mp4", name="Bench", location={"road": "B1"}))
        store.publish_state("c1", frame_state(1))
        client.persist(store.keys.cam("c1", "latest"))  # no TTL during the run
        t0 = time.perf_counter()
        scene = render_latency_scene(Path(tmp) / "scene")
        render_s = time.perf_counter() - t0
        proc, base = start_api(srv.url)
        lat: dict[str, Any] = {}
        try:
            load = os.getloadavg()[0]
            print(f"API: {base} (own process), Redis {srv.url}; {os.cpu_count()} CPUs, load average {load:.1f}")
            print(
                "CPU-bound on a loaded machine: the latency, GET throughput and fan-out figures (all processes "
                "share these cores); not CPU-bound: the CPU cost per request/message and the memory figures."
            )
            if args.latency_s > 0:
                lat = frame_to_alert_latency(base, srv.url, store, scene, args.latency_s)
                ok = "meets" if lat["p99_ms"] < 150 else "MISSES"
                print(
                    f"frame arrival -> alert on a WebSocket client [CPU-bound]: live MJPEG camera (rear_end scene "
                    f"{LATENCY_SCENE['width']}x{LATENCY_SCENE['height']}, 25 fps, rendered in {render_s:.0f} s) -> "
                    f"worker process (real pipeline) -> Redis -> API -> WS: {lat['matched']}/{lat['alerts']} alerts, "
                    f"p50 {lat['p50_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms, max {lat['max_ms']:.1f} ms "
                    f"({ok} the p99 < 150 ms target); crash alerts only ({lat['crash_alerts']}): "
                    f"p50 {lat['crash_p50_ms']:.1f} ms, p99 {lat['crash_p99_ms']:.1f} ms; split: arrival -> alert in "
                    f"Redis (worker: pipeline+publish) p50 {lat['worker_p50_ms']:.1f} / p99 {lat['worker_p99_ms']:.1f}"
                    f" ms, Redis -> WS client p50 {lat['delivery_p50_ms']:.1f} / p99 {lat['delivery_p99_ms']:.1f} ms; "
                    f"worker {lat['fps']} fps, "
                    f"{lat['frames']} frames, {lat['dropped']} dropped (newest-frame policy), "
                    f"last frame age {lat['frame_age_ms']} ms"
                )
            c0 = cpu_seconds(proc.pid)
            g = asyncio.run(get_throughput(base, args.seconds, args.concurrency))
            n_req = g["rps"] * args.seconds
            cpu_req = (cpu_seconds(proc.pid) - c0) / max(1.0, n_req)
            print(
                f"live-state GET /cameras/c1/vehicles (20 vehicles), {args.concurrency} concurrent [CPU-bound]: "
                f"{g['rps']:.0f} req/s, p50 {g['p50_ms']:.1f} ms, p99 {g['p99_ms']:.1f} ms, errors {g['errors']}; "
                f"API CPU {cpu_req * 1e3:.2f} ms/request (= {1 / cpu_req:.0f} req/s per core)"
            )
            c0 = cpu_seconds(proc.pid)
            w = asyncio.run(ws_fanout(base, store, args.clients, args.alerts))
            cpu_msg = (cpu_seconds(proc.pid) - c0) / max(1, w["delivered"])
            print(
                f"WebSocket fan-out [CPU-bound]: {w['clients']} clients x {w['alerts']} alerts: delivered "
                f"{w['delivered']}/{w['expected']}, duplicates {w['duplicates']}, publish->client p50 "
                f"{w['p50_ms']:.1f} ms, p99 {w['p99_ms']:.1f} ms, {w['msgs_per_s']:.0f} msgs/s; API CPU "
                f"{cpu_msg * 1e6:.0f} us/message (incl. the {w['clients']} handshakes)"
            )
        finally:
            proc.terminate()
            proc.wait(10)
        m = memory_per_camera(client, store)
        print(
            f"Redis memory per camera at the default bounds: state stream {m['state_entries']} entries = "
            f"{m['state_stream_mib']:.2f} MiB ({m['bytes_per_state']:.0f} B per 20-vehicle state); "
            f"{m['bytes_per_alert']:.0f} B per alert (global + camera stream)"
        )
        rate = lat.get("alerts_per_s") or 0.0
        h = per_camera_hour(m, rate, float(lat.get("latest_keys_bytes") or 0))
        print(
            f"Redis memory per camera-hour at 25 fps: {h['frames_h']:.0f} states written "
            f"({h['written_states_mib']:.0f} MiB of writes), {h['kept_states_mib']:.1f} MiB kept (bounded at "
            f"{Settings().state_stream_maxlen} entries); alerts at the crash scene's {rate:.2f}/s = "
            f"{h['alerts_h']:.0f}/h, {h['kept_alerts']:.0f} kept = {h['kept_alerts_mib']:.1f} MiB; latest "
            f"state/danger map/JPEG {h['latest_mib']:.2f} MiB; total after an hour {h['total_mib']:.1f} MiB, "
            f"and never more than {h['cap_mib']:.1f} MiB per camera (+ its share of the global alert stream)"
        )
        client.close()


if __name__ == "__main__":
    main()
