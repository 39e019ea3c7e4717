"""Ingest workers against a real Redis server, real worker processes and real (file / HTTP) cameras."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import redis
from _live_sources import CounterProcessor, MjpegServer, decode_counter, write_video

from service.camera_config import CameraConfig
from service.redis_server import EmbeddedRedis
from service.settings import Settings
from service.store import Store
from workers.leases import LeaseManager, fair_share, plan_leases
from workers.sources import SourceOptions
from workers.store_adapter import WorkerStore
from workers.worker import AlertOutbox, Worker, WorkerOptions, redis_client

REPO = Path(__file__).resolve().parents[1]
TTL = 1.5  # lease time of the worker processes in these tests (s)


# ---- fixtures ------------------------------------------------------------------------------


@pytest.fixture
def store(redis_url: str) -> Iterator[WorkerStore]:
    """conftest's real Redis (flushed), seen through the worker's store (``redis_server`` can stop it)."""
    client = redis_client(redis_url)
    yield WorkerStore(Store.from_settings(client, Settings()))
    client.close()


def wait_for(pred: Callable[[], object], limit_s: float, what: str, step: float = 0.05) -> object:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            value = pred()
        except redis.ConnectionError:
            value = None
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {limit_s} s waiting for {what}")


def spawn_worker(url: str, worker_id: str, tmp_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "tests"), str(REPO)]), CRASHCAST_LOG_LEVEL="info")
    log = open(tmp_path / f"{worker_id}.log", "wb")  # noqa: SIM115 - handed to the child
    return subprocess.Popen(
        [sys.executable, "-m", "workers", "--redis-url", url, "--id", worker_id, "--lease-ttl", str(TTL),
         "--pipeline", "_live_sources:CounterProcessor", "--loop", "--stall-timeout", "2", *extra],
        cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip


def owners(store: WorkerStore, cams: list[str]) -> dict[str, str | None]:
    return {c: store.lease_owner(c) for c in cams}


def add_cameras(store: WorkerStore, tmp_path: Path, n: int, fps: float = 10.0) -> list[str]:
    video = write_video(tmp_path / "cam.avi", 40, fps)
    cams = [f"cam{i}" for i in range(n)]
    for c in cams:
        store.put_camera(c, CameraConfig(source=str(video), name=c, speed_limit_kmh=50))
    return cams


# ---- lease decisions (pure) ----------------------------------------------------------------


def test_plan_leases_fair_share_release_and_orphans() -> None:
    cams = [f"c{i}" for i in range(5)]
    assert fair_share(5, 2) == 3 and fair_share(5, 2, max_cameras=2) == 2 and fair_share(0, 3) == 0
    alone = plan_leases(cams, dict.fromkeys(cams), "a", 1)
    assert sorted(alone.claim) == cams and alone.release == []
    # "a" holds all five when "b" joins: "a" gives two back (its share is 3) and claims nothing.
    held = dict.fromkeys(cams, "a")
    plan = plan_leases(cams, held, "a", 2)
    assert len(plan.release) == 2 and plan.claim == []
    # "b" takes the two freed ones (its share is 3, nothing else is free).
    for c in plan.release:
        held[c] = None
    assert sorted(plan_leases(cams, held, "b", 2).claim) == sorted(plan.release)
    # Beyond its share a worker takes only orphans (free for a whole lease time), up to max_cameras.
    held = {"c0": "a", "c1": "a", "c2": "a", "c3": None, "c4": None}
    assert plan_leases(cams, held, "a", 2).claim == []
    assert sorted(plan_leases(cams, held, "a", 2, orphans={"c3", "c4"}).claim) == ["c3", "c4"]
    assert plan_leases(cams, held, "a", 2, max_cameras=4, orphans={"c3", "c4"}).claim in (["c3"], ["c4"])


def test_lease_managers_share_cameras_and_rebalance(store: WorkerStore, tmp_path: Path) -> None:
    cams = add_cameras(store, tmp_path, 4)
    a = LeaseManager(store, "wa", ttl_s=5.0)
    b = LeaseManager(store, "wb", ttl_s=5.0)
    assert a.tick() == set(cams)  # alone: takes everything
    assert b.tick() == set()  # joins: nothing is free yet
    assert len(a.tick()) == 2  # sees two workers: gives half back
    assert len(b.tick()) == 2
    assert a.owned.isdisjoint(b.owned) and a.owned | b.owned == set(cams)
    assert {v for v in owners(store, cams).values()} == {"wa", "wb"}
    # A lease stolen behind a worker's back is noticed at its next renewal and the camera dropped.
    victim = sorted(a.owned)[0]
    store.client.set(store.keys.cam(victim, "lease"), b"intruder", px=5000)
    assert victim not in a.tick()
    # A lease that vanished (Redis lost its data) is claimed again by its holder.
    mine = sorted(b.owned)[0]
    store.client.delete(store.keys.cam(mine, "lease"))
    assert mine in b.tick() and store.lease_owner(mine) == "wb"
    a.release_all()
    assert all(store.lease_owner(c) != "wa" for c in cams)


def test_alert_outbox_keeps_order_and_counts_overflow() -> None:
    from service.schemas import Alert

    def alert(i: int) -> Alert:
        return Alert(id=f"a{i}", type="conflict", frame=i, t=float(i), vehicles=[1, 2], location_m=(0, 0), severity=0.5)

    class Flaky:
        def __init__(self) -> None:
            self.up, self.got = False, []

        def publish_alert(self, cam: str, a: Alert) -> str:
            if not self.up:
                raise redis.ConnectionError("down")
            self.got.append(a.id)
            return "0-1"

    box, sink = AlertOutbox(maxlen=3), Flaky()
    box.add("c", [alert(i) for i in range(4)])  # one more than fits: the oldest is dropped, and counted
    assert len(box) == 3 and box.overflowed == 1
    with pytest.raises(redis.ConnectionError):
        box.flush(sink)
    assert len(box) == 3
    sink.up = True
    assert box.flush(sink) == 3 and sink.got == ["a1", "a2", "a3"] and len(box) == 0


# ---- one worker, in this process -----------------------------------------------------------


def run_in_thread(worker: Worker) -> threading.Thread:
    th = threading.Thread(target=worker.run, daemon=True)
    th.start()
    return th


def test_worker_publishes_and_applies_a_config_change_without_restart(store: WorkerStore, tmp_path: Path) -> None:
    video_a = write_video(tmp_path / "a.avi", 30, 20.0, level=0)
    video_b = write_video(tmp_path / "b.avi", 30, 20.0, level=90)
    store.put_camera("c1", CameraConfig(source=f"file://{video_a}?loop=1", name="North gate", speed_limit_kmh=50))
    built: list[CameraConfig] = []

    def factory(cfg: CameraConfig) -> CounterProcessor:
        built.append(cfg)
        return CounterProcessor(cfg)

    opts = WorkerOptions(worker_id="w1", lease_ttl_s=3.0, status_interval_s=0.3, jpeg_max_fps=5.0)
    worker = Worker(store, factory, opts)
    th = run_in_thread(worker)
    try:
        wait_for(lambda: (store.get_danger_map("c1") or {}).get("speed_limit_kmh") == 50, 10.0, "first frames")
        runner = worker.runners["c1"]
        # What a frame publishes: the state (camera and capture time filled in), the JPEG, the status.
        state = store.latest_state("c1")
        assert state is not None and state.camera == "c1" and state.captured_at is not None
        jpeg = store.get_frame_jpeg("c1")
        assert jpeg is not None and jpeg[:2] == b"\xff\xd8"
        status = wait_for(lambda: (s := store.get_status("c1")) and s.online and s.frames > 3 and s, 5.0, "status")
        assert status.worker == "w1" and status.fps > 0 and status.frame_age_ms is not None
        assert status.last_frame_at is not None and status.dropped_frames >= 0
        alerts, _ = store.read_alerts(camera="c1")
        assert alerts and alerts[0][1].camera_name == "North gate" and alerts[0][1].camera == "c1"
        assert store.metrics("c1").get("frames_total", 0) >= 1

        # New config (speed limit and source): applied by the same running worker, no restart.
        # Looping, so that it still has frames for this test to read whenever the worker switches to it
        # (played once, the worker may take all 30 of its frames before the test reads one).
        source_b = f"file://{video_b}?loop=1"
        v2 = store.put_camera("c1", CameraConfig(source=source_b, name="North gate", speed_limit_kmh=80))
        wait_for(lambda: (store.get_danger_map("c1") or {}).get("speed_limit_kmh") == 80, 5.0, "the new config")
        assert worker.runners["c1"] is runner and th.is_alive() and runner.version == v2
        assert [c.speed_limit_kmh for c in built] == [50, 80]
        wait_for(lambda: runner.source is not None and runner.source.url == source_b, 5.0, "the new source")
        frame = wait_for(lambda: runner.source.read(timeout=1.0), 5.0, "a frame of the new source")
        assert frame.image[20:, :].mean() == pytest.approx(90, abs=6)  # video b's grey level
    finally:
        worker.stop_event.set()
        th.join(15)
    assert not th.is_alive()
    assert store.lease_owner("c1") is None  # given back on shutdown
    final = store.get_status("c1")
    assert final is not None and not final.online


def test_redis_restarted_under_a_running_worker_loses_no_alert(
    store: WorkerStore, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    produced: list[str] = []

    class Recording(CounterProcessor):
        def process(self, frame, t, frame_idx):  # noqa: ANN001, ANN201 - the processor protocol
            result = super().process(frame, t, frame_idx)
            produced.extend(a.id for a in result.alerts)
            return result

    with MjpegServer(fps=20) as cam:
        store.put_camera("live", CameraConfig(source=cam.url, name="live"))
        opts = WorkerOptions(
            worker_id="w-redis",
            lease_ttl_s=2.0,
            status_interval_s=0.3,
            redis_retry_initial_s=0.1,
            redis_retry_max_s=0.5,
            source=SourceOptions(stall_timeout_s=2.0, backoff_initial_s=0.05, backoff_max_s=0.3),
        )
        worker = Worker(store, Recording, opts)
        th = run_in_thread(worker)
        try:
            wait_for(lambda: len(produced) >= 3, 10.0, "alerts before the outage")
            redis_server.stop()  # Redis goes away (saving its data, as a restart would)
            n_before_down = len(produced)
            wait_for(lambda: len(produced) >= n_before_down + 4 and len(worker.outbox) > 0, 10.0, "alerts while down")
            assert not worker.gate.up
            redis_server.start()  # same port, same data
            frame_before = worker.runners["live"].stats.frames
            wait_for(lambda: len(worker.outbox) == 0 and worker.gate.up, 10.0, "the outbox to drain")
            wait_for(lambda: worker.runners["live"].stats.frames > frame_before + 3, 10.0, "frames after the restart")
            wait_for(lambda: store.lease_owner("live") == "w-redis", 5.0, "the lease after the restart")
        finally:
            worker.stop_event.set()
            th.join(15)
    stored = [a.id for _, a in store.read_alerts(camera="live", limit=10_000)[0]]
    assert produced and set(produced) <= set(stored), f"lost: {sorted(set(produced) - set(stored))}"
    assert worker.gate.outages >= 1 and worker.outbox.overflowed == 0
    counters = sorted(int(i.split("-")[1]) for i in set(stored))
    assert all(c % CounterProcessor.EVERY == 0 for c in counters)
    print(f"\nredis restart: {len(produced)} alerts produced, {len(set(stored))} stored, "
          f"{len(stored) - len(set(stored))} duplicate writes, outages {worker.gate.outages}")  # fmt: skip


# ---- worker processes ----------------------------------------------------------------------


def test_two_worker_processes_share_cameras_and_take_over_a_killed_one(
    store: WorkerStore, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    cams = add_cameras(store, tmp_path, 4)
    wa = spawn_worker(redis_server.url, "wa", tmp_path)
    wb = spawn_worker(redis_server.url, "wb", tmp_path)
    try:
        wait_for(
            lambda: sorted(owners(store, cams).values(), key=str) == ["wa", "wa", "wb", "wb"],
            30.0,
            "both workers to hold two cameras each",
        )
        # Both really serve their cameras: fresh states for all four.
        wait_for(lambda: all(store.latest_state(c) for c in cams), 10.0, "states from every camera")
        held_by_a = [c for c, o in owners(store, cams).items() if o == "wa"]
        t_kill = time.monotonic()
        wa.send_signal(signal.SIGKILL)
        wa.wait(10)
        wait_for(lambda: set(owners(store, cams).values()) == {"wb"}, TTL * 4 / 3 + 5.0, "wb to take over")
        takeover = time.monotonic() - t_kill
        last = {c: store.latest_state(c).frame for c in held_by_a}
        wait_for(lambda: all(store.latest_state(c).frame != last[c] for c in held_by_a), 10.0, "wb to serve them")
        print(f"\ntake-over of a SIGKILLed worker's cameras: {takeover:.2f} s (lease TTL {TTL} s)")
        assert wb.poll() is None
    finally:
        for p in (wa, wb):
            if p.poll() is None:
                p.kill()
            p.wait(10)


def test_sigterm_shuts_a_worker_down_cleanly_and_releases_its_leases(
    store: WorkerStore, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    cams = add_cameras(store, tmp_path, 2)
    w = spawn_worker(redis_server.url, "wt", tmp_path)
    try:
        wait_for(lambda: set(owners(store, cams).values()) == {"wt"}, 30.0, "the worker to hold both cameras")
        wait_for(lambda: all((s := store.get_status(c)) and s.online for c in cams), 10.0, "cameras online")
        w.send_signal(signal.SIGTERM)
        rc = w.wait(15)
    finally:
        if w.poll() is None:
            w.kill()
            w.wait()
    assert rc == 0
    assert owners(store, cams) == dict.fromkeys(cams)  # released at once, not left to expire
    assert all(not store.get_status(c).online for c in cams)
    assert "wt" not in store.live_workers()
    assert "stopped" in (tmp_path / "wt.log").read_text()


def test_a_worker_that_loses_a_lease_stops_that_camera(store: WorkerStore, tmp_path: Path) -> None:
    cams = add_cameras(store, tmp_path, 2)
    worker = Worker(store, CounterProcessor, WorkerOptions(worker_id="w-lose", lease_ttl_s=0.9, status_interval_s=0.2))
    th = run_in_thread(worker)
    try:
        wait_for(lambda: set(worker.runners) == set(cams), 10.0, "both cameras running")
        # Another worker holds cam0 now (as after a network partition longer than the lease).
        store.client.set(store.keys.cam("cam0", "lease"), b"w-other", px=60_000)
        wait_for(lambda: set(worker.runners) == {"cam1"}, 5.0, "cam0 to be stopped")
        assert store.lease_owner("cam0") == "w-other" and store.lease_owner("cam1") == "w-lose"
        # Deleting a camera stops it too, and its lease is given back.
        store.delete_camera("cam1")
        wait_for(lambda: not worker.runners, 5.0, "cam1 to be stopped")
        assert store.lease_owner("cam1") is None
    finally:
        worker.stop_event.set()
        th.join(15)


def test_worker_reports_a_camera_whose_pipeline_cannot_be_built(store: WorkerStore, tmp_path: Path) -> None:
    video = write_video(tmp_path / "a.avi", 10, 20.0)
    store.put_camera("nocal", CameraConfig(source=str(video)))  # no calibration: the real pipeline refuses
    worker = Worker(store, None, WorkerOptions(worker_id="w-nocal", lease_ttl_s=3.0, status_interval_s=0.2))
    th = run_in_thread(worker)
    try:
        status = wait_for(lambda: (s := store.get_status("nocal")) and s.error and s, 10.0, "an error status")
        assert "no calibration" in status.error and not status.online
    finally:
        worker.stop_event.set()
        th.join(15)


def test_worker_refuses_frames_the_calibration_was_not_made_for(store: WorkerStore, tmp_path: Path) -> None:
    """A stream of 64x48 frames under a calibration whose principal point is (640, 360) (made on 1280x720):
    the real pipeline measures none of its frames, and the camera's status says why."""
    video = write_video(tmp_path / "a.avi", 20, 20.0)
    cal = {"vp1": [700.0, -200.0], "vp2": [-3000.0, 400.0], "pp": [640.0, 360.0], "scale": 0.05}
    store.put_camera("misfit", CameraConfig(source=str(video), calibration=cal))
    worker = Worker(store, None, WorkerOptions(worker_id="w-misfit", lease_ttl_s=3.0, status_interval_s=0.2))
    th = run_in_thread(worker)
    try:
        status = wait_for(lambda: (s := store.get_status("misfit")) and s.error and s, 10.0, "an error status")
        assert "principal point (640, 360) lies outside the 64x48 frame" in status.error, status.error
        assert status.frames == 0  # no state was published from a frame it cannot measure
    finally:
        worker.stop_event.set()
        th.join(15)


def test_counter_processor_reads_the_frame_it_is_given(tmp_path: Path) -> None:
    # The test processor measures the frame itself (its counter), so alerts map to real frames.
    from _live_sources import encode_counter

    proc = CounterProcessor(CameraConfig(source="x.avi", name="p"))
    assert decode_counter(encode_counter(1234)) == 1234
    res = proc.process(encode_counter(10), 0.5, 3)
    assert [a.id for a in res.alerts] == ["p-10"] and res.state.frame == 3
    assert proc.process(encode_counter(11), 0.55, 4).alerts == []


DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_default_factory_builds_the_real_pipeline_from_a_camera_config() -> None:
    video, cal = DATA / "videos" / "kraten_cars.mp4", DATA / "calibrations" / "kraten_cars.calibration.json"
    if not video.is_file() or not cal.is_file():
        pytest.skip(f"needs {video} and {cal} (../shared/data)")
    import json

    from workers.pipeline_factory import ProcessorUnavailableError, default_pipeline_factory
    from workers.sources import VideoSource

    with pytest.raises(ProcessorUnavailableError, match="no calibration"):
        default_pipeline_factory(CameraConfig(source=str(video)))
    cfg = CameraConfig(source=str(video), calibration=json.loads(cal.read_text()), speed_limit_kmh=60)
    proc = default_pipeline_factory(cfg)
    assert proc.pipeline.config.danger.speed_limit_kmh == 60
    with VideoSource(str(video), SourceOptions(realtime=False)) as src:
        for _ in range(3):
            f = src.read(timeout=10.0)
            res = proc.process(f.image, f.t, f.index)
            assert res.state.frame == f.index and res.state.t == f.t
    drawn = proc.annotate(f.image, res)
    assert drawn.shape == f.image.shape and drawn is not f.image
