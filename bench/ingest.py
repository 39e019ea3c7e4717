"""Ingest figures: source throughput, frame age through a worker and Redis, drops under a slow pipeline.

    python bench/ingest.py [--seconds 6]

Uses a real embedded Redis, the real worker and the local HTTP MJPEG / RTSP cameras of the
tests (``tests/_live_sources.py``).  Frame age is measured end to end: the Redis stream id of
each published state (the server's clock at XADD) minus the frame's capture time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from _live_sources import MjpegServer, RtspServer, write_video  # noqa: E402

from service.camera_config import CameraConfig  # noqa: E402
from service.redis_server import EmbeddedRedis  # noqa: E402
from service.schemas import FrameState  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.store import Store  # noqa: E402
from workers.sources import SourceOptions, VideoSource  # noqa: E402
from workers.store_adapter import WorkerStore  # noqa: E402
from workers.worker import Worker, WorkerOptions, redis_client  # noqa: E402

DATA = ROOT.parent / "shared" / "data"


class Result:
    def __init__(self, state: FrameState) -> None:
        self.state, self.alerts, self.danger_map, self.annotated = state, [], None, None


class Busy:
    """A processor that takes ``cost_s`` per frame (a stand-in for a slow detector)."""

    def __init__(self, cost_s: float) -> None:
        self.cost_s = cost_s

    def __call__(self, config: CameraConfig) -> Busy:
        return self

    def process(self, frame: np.ndarray, t: float, frame_idx: int) -> Result:
        if self.cost_s:
            time.sleep(self.cost_s)
        return Result(FrameState(frame=frame_idx, t=t))


def file_throughput(path: Path) -> None:
    with VideoSource(str(path), SourceOptions(realtime=False, decode_threads=1)) as src:
        t0, n, shape = time.perf_counter(), 0, None
        while (f := src.read(timeout=5.0)) is not None:
            n, shape = n + 1, f.image.shape
        wall = time.perf_counter() - t0
    print(f"file, as fast as possible: {path.name} {shape[1]}x{shape[0]}: {n} frames, {n / wall:.0f} frames/s")


def worker_run(store: WorkerStore, url: str, cost_s: float, seconds: float, label: str) -> None:
    cam = "bench-" + "".join(c if c.isalnum() else "-" for c in label)[:50]
    store.put_camera(cam, CameraConfig(source=url, name=cam))
    worker = Worker(store, Busy(cost_s), WorkerOptions(worker_id=f"w-{cam}", lease_ttl_s=5.0))
    th = threading.Thread(target=worker.run, daemon=True)
    th.start()
    time.sleep(seconds)
    runner = worker.runners.get(cam)
    src = runner.source.status() if runner and runner.source else None
    worker.stop_event.set()
    th.join(15)
    entries = store.client.xrange(store.state_key(cam), count=100_000)
    ages = []
    for sid, fields in entries:
        st = Store.decode_state({k.decode(): v for k, v in fields.items()})
        ages.append(int(sid.decode().split("-")[0]) / 1000.0 - st.captured_at)
    ages_ms = np.array(ages[5:]) * 1000.0  # skip the connection's first burst
    if src is None or not len(ages_ms):
        print(f"{label}: no frames")
        return
    print(
        f"{label}: pipeline {cost_s * 1000:.0f} ms/frame: camera {src.frames_captured / seconds:.1f} fps, "
        f"processed {len(entries) / seconds:.1f} fps, dropped {src.dropped} of {src.frames_captured} "
        f"({100.0 * src.dropped / max(1, src.frames_captured):.0f} %); frame age capture->Redis "
        f"p50 {np.percentile(ages_ms, 50):.1f} ms, p99 {np.percentile(ages_ms, 99):.1f} ms, max {ages_ms.max():.1f} ms"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=6.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        video = DATA / "videos" / "kraten_cars.mp4"
        file_throughput(video if video.is_file() else write_video(Path(tmp) / "v.avi", 300, 25.0))
        redis_srv = EmbeddedRedis(Path(tmp) / "redis")
        redis_srv.start()
        try:
            store = WorkerStore(Store.from_settings(redis_client(redis_srv.url), Settings()))
            for label, camera in (("http-mjpeg", MjpegServer), ("rtsp", RtspServer)):
                with camera(fps=25) as cam:
                    worker_run(store, cam.url, 0.0, args.seconds, f"{label} 25 fps, fast pipeline")
                    worker_run(store, cam.url, 0.1, args.seconds, f"{label} 25 fps, slow pipeline")
        finally:
            redis_srv.stop()


if __name__ == "__main__":
    main()
