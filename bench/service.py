"""Service figures: live-state GET throughput, WebSocket fan-out, Redis memory per camera.

    python bench/service.py [--seconds 5] [--clients 200] [--alerts 50] [--concurrency 32]

Runs a real embedded Redis and the real API as its own process (``crashcast api``), and loads it
with real HTTP and WebSocket clients from this process:

* ``GET /api/v1/cameras/{id}/vehicles`` throughput (requests/s, latency p50/p99) with a frame of
  20 vehicles;
* WebSocket fan-out: ``--clients`` dashboards on ``/ws/alerts``, ``--alerts`` alerts published
  through the store (as a worker does); latency from ``publish_alert`` returning to each client
  receiving it (p50/p99 over all deliveries), and whether every client got every alert once;
* Redis memory of one camera at the default stream bounds (its state stream full), and per alert.

The frame-to-alert latency (a frame's arrival to its alert on a WebSocket client) is added by the
pipeline benchmark that runs a worker (see the lead's notes).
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
import time
from pathlib import Path

import httpx
import numpy as np
import redis

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]

from service.camera_config import CameraConfig  # noqa: E402
from service.redis_server import EmbeddedRedis, free_port  # noqa: E402
from service.schemas import Alert, FrameState, VehicleState  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.store import Store  # noqa: E402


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
    return {
        "state_entries": client.xlen(key),
        "state_stream_mib": stream_b / 2**20,
        "bytes_per_alert": (after - before + cam_alerts) / 1000.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--clients", type=int, default=200)
    ap.add_argument("--alerts", type=int, default=50)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, EmbeddedRedis(Path(tmp) / "redis") as srv:
        client = redis.Redis.from_url(srv.url)
        store = Store(client)
        store.put_camera("c1", CameraConfig(source="bench.mp4", name="Bench", location={"road": "B1"}))
        store.publish_state("c1", frame_state(1))
        client.persist(store.keys.cam("c1", "latest"))  # no TTL during the run
        proc, base = start_api(srv.url)
        try:
            load = os.getloadavg()[0]
            print(f"API: {base} (own process), Redis {srv.url}; {os.cpu_count()} CPUs, load average {load:.1f}")
            c0 = cpu_seconds(proc.pid)
            g = asyncio.run(get_throughput(base, args.seconds, args.concurrency))
            n_req = g["rps"] * args.seconds
            cpu_req = (cpu_seconds(proc.pid) - c0) / max(1.0, n_req)
            print(
                f"live-state GET /cameras/c1/vehicles (20 vehicles), {args.concurrency} concurrent: "
                f"{g['rps']:.0f} req/s, p50 {g['p50_ms']:.1f} ms, p99 {g['p99_ms']:.1f} ms, errors {g['errors']}; "
                f"API CPU {cpu_req * 1e3:.2f} ms/request (= {1 / cpu_req:.0f} req/s per core)"
            )
            c0 = cpu_seconds(proc.pid)
            w = asyncio.run(ws_fanout(base, store, args.clients, args.alerts))
            cpu_msg = (cpu_seconds(proc.pid) - c0) / max(1, w["delivered"])
            print(
                f"WebSocket fan-out: {w['clients']} clients x {w['alerts']} alerts: delivered {w['delivered']}/"
                f"{w['expected']}, duplicates {w['duplicates']}, publish->client p50 {w['p50_ms']:.1f} ms, "
                f"p99 {w['p99_ms']:.1f} ms, {w['msgs_per_s']:.0f} msgs/s; API CPU {cpu_msg * 1e6:.0f} us/message "
                "(incl. the 200 handshakes)"
            )
        finally:
            proc.terminate()
            proc.wait(10)
        m = memory_per_camera(client, store)
        print(
            f"Redis memory per camera at the default bounds: state stream {m['state_entries']} entries = "
            f"{m['state_stream_mib']:.2f} MiB (steady state: bounded, not growing per hour); "
            f"{m['bytes_per_alert']:.0f} B per alert (global + camera stream)"
        )
        client.close()


if __name__ == "__main__":
    main()
