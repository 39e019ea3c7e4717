"""The ingest worker: serves the cameras it holds leases on, one thread per camera.

Per camera a :class:`CameraRunner` thread takes the newest frame from its source (whose own
reader thread grabs continuously), runs the camera's processor and publishes to Redis, in this
order: alerts (so an alert is in Redis before anything else is told of it), the frame state,
the danger map and the annotated JPEG (both rate-limited), and every second the camera status.

Redis may go away: every Redis call is guarded; while it is down the worker goes on
processing, keeps the alerts it produces in a bounded, ordered local outbox (published as soon
as Redis answers again; an overflow is counted and logged, never silent), drops states and
frames (they are "latest" data and would be stale), and retries with capped back-off shared
by all its cameras so a dead server is not hammered once per frame.

Camera config and calibration changes are seen through the camera's version key (polled a
few times a second): the processor is rebuilt at once, and the source re-opened if its URL
changed.  The processor is built by a *pipeline factory* ``(CameraConfig) -> processor`` whose
``process(frame, t, frame_idx)`` returns an object with ``state`` and ``alerts`` and optionally
``danger_map``, ``annotated`` and ``timing_ms`` (``service.pipeline.FrameResult``); a processor
with an ``annotate(frame, result)`` method draws the JPEG frames only when one is due.  The
default factory (``workers.pipeline_factory``) builds ``service.pipeline.CameraPipeline``.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import signal
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import cv2
import numpy as np

from service.camera_config import CameraConfig, CameraStatus
from service.schemas import Alert, FrameState
from workers.backoff import Backoff
from workers.leases import REDIS_ERRORS, LeaseManager
from workers.pipeline_factory import ProcessorUnavailableError, default_pipeline_factory
from workers.sources import SourceError, SourceOptions, VideoSource

log = logging.getLogger(__name__)

__all__ = [
    "ProcessorUnavailableError",
    "Worker",
    "WorkerOptions",
    "default_pipeline_factory",
    "options_from_settings",
    "run_worker",
]


class Processor(Protocol):
    def process(self, frame: np.ndarray, t: float, frame_idx: int) -> Any: ...


PipelineFactory = Callable[[CameraConfig], Processor]


class WorkerStore(Protocol):
    """What the worker needs from ``service.store.Store``."""

    def get_camera(self, cam_id: str) -> tuple[CameraConfig, int] | None: ...
    def camera_version(self, cam_id: str) -> int | None: ...
    def publish_state(self, cam_id: str, state: FrameState) -> Any: ...
    def publish_alert(self, cam_id: str, alert: Alert) -> Any: ...
    def put_danger_map(self, cam_id: str, danger: dict) -> Any: ...
    def put_frame_jpeg(self, cam_id: str, jpeg: bytes) -> Any: ...
    def put_status(self, cam_id: str, status: CameraStatus) -> Any: ...


def load_factory(spec: str) -> PipelineFactory:
    """``"package.module:callable"`` -> the callable (``--pipeline`` on the command line)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"pipeline factory must be 'module:callable', got {spec!r}")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"cannot import pipeline factory module {module_name!r}: {err}") from err
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"pipeline factory {spec!r} is not callable")
    return obj


def default_worker_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


@dataclass(frozen=True)
class WorkerOptions:
    worker_id: str = field(default_factory=default_worker_id)
    lease_ttl_s: float = 10.0
    max_cameras: int | None = None
    jpeg_max_fps: float = 5.0
    jpeg_quality: int = 80
    danger_map_max_fps: float = 2.0
    status_interval_s: float = 1.0
    config_poll_s: float = 0.2
    alert_outbox_max: int = 10_000
    redis_retry_initial_s: float = 0.2
    redis_retry_max_s: float = 5.0
    source: SourceOptions = field(default_factory=SourceOptions)
    # OpenCV's own worker threads per call (None: OpenCV's default, one per core).  With several
    # cameras the camera threads already fill the cores; 1 avoids oversubscribing small machines.
    cv_threads: int | None = None

    def __post_init__(self) -> None:
        checks = {
            "lease_ttl_s": self.lease_ttl_s > 0,
            "jpeg_max_fps": self.jpeg_max_fps >= 0,
            "danger_map_max_fps": self.danger_map_max_fps >= 0,
            "status_interval_s": self.status_interval_s > 0,
            "config_poll_s": self.config_poll_s > 0,
            "alert_outbox_max": self.alert_outbox_max >= 1,
            "jpeg_quality": 1 <= self.jpeg_quality <= 100,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid worker options: {', '.join(f'{k}={getattr(self, k)}' for k in bad)}")


def options_from_settings(settings: Any, **overrides: Any) -> WorkerOptions:
    """`WorkerOptions` from ``Settings`` fields ``worker_*`` where they exist (env ``CRASHCAST_WORKER_*``)."""
    names = {
        "lease_ttl_s": "worker_lease_ttl_s",
        "max_cameras": "worker_max_cameras",
        "jpeg_max_fps": "worker_jpeg_fps",
        "status_interval_s": "worker_status_interval_s",
        "alert_outbox_max": "worker_alert_outbox_max",
    }
    values = {
        opt: getattr(settings, field) for opt, field in names.items() if getattr(settings, field, None) is not None
    }
    values.update(overrides)
    return WorkerOptions(**values)


class RedisGate:
    """Shared by a worker's threads: after a Redis failure, nobody calls Redis until the back-off has passed."""

    def __init__(self, initial_s: float, max_s: float) -> None:
        self._backoff = Backoff(initial_s, max(initial_s, max_s), 2.0, 0.5)
        self._lock = threading.Lock()
        self._retry_at = 0.0
        self.up = True
        self.failures = 0
        self.outages = 0

    def allowed(self) -> bool:
        return self.up or time.monotonic() >= self._retry_at

    def failed(self, err: BaseException) -> None:
        with self._lock:
            self.failures += 1
            if self.up:
                self.outages += 1
                log.warning("Redis unreachable (%s): processing goes on, alerts are kept until it is back", err)
            self.up = False
            self._retry_at = time.monotonic() + self._backoff.next_delay()

    def succeeded(self) -> None:
        if not self.up:
            with self._lock:
                if not self.up:
                    log.info("Redis reachable again")
                self.up = True
                self._backoff.reset()


class AlertOutbox:
    """Alerts not yet in Redis, oldest first, bounded; flushing stops at the first failure (order kept)."""

    def __init__(self, maxlen: int) -> None:
        self.maxlen = maxlen
        self._q: deque[tuple[str, Alert]] = deque()
        self._lock = threading.Lock()
        self.published = 0
        self.overflowed = 0

    def __len__(self) -> int:
        return len(self._q)

    def add(self, cam_id: str, alerts: Iterable[Alert]) -> None:
        with self._lock:
            for alert in alerts:
                if len(self._q) >= self.maxlen:
                    lost_cam, lost = self._q.popleft()
                    self.overflowed += 1
                    log.error(
                        "alert outbox full (%d): dropping the oldest alert %s (%s) of camera %s; %d dropped so far",
                        self.maxlen,
                        lost.id,
                        lost.type,
                        lost_cam,
                        self.overflowed,
                    )
                self._q.append((cam_id, alert))

    def flush(self, store: WorkerStore) -> int:
        """Publish queued alerts in order; raises the Redis error that stopped it (what is left stays queued)."""
        sent = 0
        with self._lock:
            while self._q:
                cam_id, alert = self._q[0]
                store.publish_alert(cam_id, alert)
                self._q.popleft()
                sent += 1
                self.published += 1
        return sent


@dataclass
class CameraStats:
    frames: int = 0
    process_errors: int = 0
    rebuilds: int = 0
    alerts: int = 0
    states_unpublished: int = 0
    jpegs: int = 0
    last_frame_at: float | None = None
    frame_age_ms: float | None = None
    process_ms: float | None = None
    fps: float = 0.0


class CameraRunner:
    """One camera: its source, its processor, its publishing; runs in its own thread."""

    def __init__(
        self,
        cam_id: str,
        store: WorkerStore,
        factory: PipelineFactory,
        options: WorkerOptions,
        gate: RedisGate,
        outbox: AlertOutbox,
    ) -> None:
        self.cam_id = cam_id
        self.store = store
        self.factory = factory
        self.options = options
        self.gate = gate
        self.outbox = outbox
        self.stats = CameraStats()
        self.config: CameraConfig | None = None
        self.version: int | None = None
        self.processor: Processor | None = None
        self._segment = 0  # the source's segment (see Frame.segment) the processor has seen
        self.source: VideoSource | None = None
        self.error: str | None = None
        self.deleted = False
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{cam_id}", daemon=True)
        self._next_config_check = 0.0
        self._next_status = 0.0
        self._next_jpeg = 0.0
        self._next_danger = 0.0
        self._proc_times: deque[float] = deque(maxlen=32)
        self._dropped_reported = 0

    # ---- lifecycle -----------------------------------------------------------------------

    def start(self) -> CameraRunner:
        self._thread.start()
        return self

    def alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        if self.source is not None:
            self.source.stop()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.config is None and not self._load_config():
                    self._stop.wait(self.options.config_poll_s * 2)
                    continue
                self._step()
        except Exception:  # a bug must not leave a camera silently dead: log it; the worker restarts us
            log.exception("camera %s: runner crashed", self.cam_id)
            self.error = "runner crashed (see worker log)"
        finally:
            if self.source is not None:
                self.source.stop()
            self._publish_status(final=True)

    # ---- config --------------------------------------------------------------------------

    def _redis(self, fn: Callable[[], Any]) -> tuple[bool, Any]:
        """Call Redis through the shared gate; (False, None) while it is down."""
        if not self.gate.allowed():
            return False, None
        try:
            value = fn()
        except REDIS_ERRORS as err:
            self.gate.failed(err)
            return False, None
        self.gate.succeeded()
        return True, value

    def _load_config(self) -> bool:
        ok, got = self._redis(lambda: self.store.get_camera(self.cam_id))
        if not ok:
            return False
        if got is None:
            self.deleted = True
            self.error = "camera deleted"
            self._stop.set()
            return False
        config, version = got
        self._apply(config, version)
        return True

    def _apply(self, config: CameraConfig, version: int | None) -> None:
        old = self.config
        self.config, self.version = config, version
        try:
            self.processor = self.factory(config)
            self.stats.rebuilds += 1
            self.error = None
            if old is not None:
                log.info("camera %s: config version %s applied", self.cam_id, version)
        except Exception as err:  # a factory may fail for any config reason; report it, keep serving the old one
            keep = self.processor is not None and old is not None and old.source == config.source
            self.error = f"cannot build the camera's pipeline for config version {version}: {err}" + (
                "; still processing with the previous config" if keep else ""
            )
            log.warning("camera %s: %s", self.cam_id, self.error)
            if not keep:
                self.processor = None
        if old is None or old.source != config.source or self.source is None:
            if self.source is not None:
                self.source.stop()
                self.source = None
            try:
                self.source = VideoSource(config.source, self._source_options(config.source)).start()
                self._dropped_reported = 0
            except SourceError as err:
                self.error = f"bad source: {err}"
                log.warning("camera %s: %s", self.cam_id, self.error)

    def _source_options(self, url: str) -> SourceOptions:
        """File URLs may carry ``?loop=1`` / ``?realtime=0`` (e.g. a looping demo video)."""
        from urllib.parse import parse_qs, urlparse

        opts = self.options.source
        if url.startswith("file:"):
            query = parse_qs(urlparse(url).query)
            truthy = {"1", "true", "yes", "on"}
            if "loop" in query:
                opts = replace(opts, loop=query["loop"][-1].lower() in truthy)
            if "realtime" in query:
                opts = replace(opts, realtime=query["realtime"][-1].lower() in truthy)
        return opts

    def _check_config(self) -> None:
        now = time.monotonic()
        if now < self._next_config_check:
            return
        self._next_config_check = now + self.options.config_poll_s
        ok, version = self._redis(lambda: self.store.camera_version(self.cam_id))
        if not ok or version == self.version:
            return
        ok, got = self._redis(lambda: self.store.get_camera(self.cam_id))
        if not ok:
            return
        if got is None:
            self.deleted = True
            self._stop.set()
            return
        self._apply(*got)

    # ---- frames --------------------------------------------------------------------------

    def _step(self) -> None:
        source = self.source
        frame = source.read(timeout=min(0.25, self.options.config_poll_s)) if source is not None else None
        if source is None:
            self._stop.wait(self.options.config_poll_s)
        self._check_config()
        if frame is not None and frame.segment != self._segment and self.config is not None:
            # A looping file jumped back to its start: vehicles would seem to teleport, so the
            # tracks and kinematics start afresh (same config, new processor).
            self._segment = frame.segment
            try:
                self.processor = self.factory(self.config)
            except Exception as err:  # keep the old one; the config was already reported good
                log.warning("camera %s: cannot restart the pipeline after a loop: %s", self.cam_id, err)
        if frame is not None and self.processor is not None:
            t0 = time.perf_counter()
            try:
                result = self.processor.process(frame.image, frame.t, frame.index)
            except Exception as err:  # one bad frame must not stop the camera
                self.stats.process_errors += 1
                if self.stats.process_errors <= 3 or self.stats.process_errors % 100 == 0:
                    log.exception(
                        "camera %s: processing frame %d failed (%d so far)",
                        self.cam_id,
                        frame.index,
                        self.stats.process_errors,
                    )
                self.error = f"processing failed: {err}"
                result = None
            self._proc_times.append(time.monotonic())
            self.stats.process_ms = (time.perf_counter() - t0) * 1000.0
            if result is not None:
                self._publish(frame.image, frame.captured_at, result)
        self._publish_status()

    def _publish(self, image: np.ndarray, captured_at: float, result: Any) -> None:
        cfg = self.config
        assert cfg is not None
        stats = self.stats
        stats.frames += 1
        stats.last_frame_at = captured_at
        alerts = [
            a.model_copy(
                update={
                    "camera": a.camera or self.cam_id,
                    "camera_name": a.camera_name or cfg.name or self.cam_id,
                    "camera_location": a.camera_location or cfg.location.model_dump(exclude_none=True),
                }
            )
            for a in (getattr(result, "alerts", None) or [])
        ]
        stats.alerts += len(alerts)
        self.outbox.add(self.cam_id, alerts)  # queued first: a Redis failure below cannot lose them
        state: FrameState = result.state.model_copy(update={"camera": self.cam_id, "captured_at": captured_at})
        if not self.gate.allowed():
            stats.states_unpublished += 1
            return
        try:
            self.outbox.flush(self.store)  # alerts before the state: an alert is in Redis before anyone is told
            t_pub = time.perf_counter()
            self.store.publish_state(self.cam_id, state)
            age_s = time.time() - captured_at
            stats.frame_age_ms = age_s * 1000.0
            self._record_metrics(age_s, time.perf_counter() - t_pub, result)
            now = time.monotonic()
            danger = getattr(result, "danger_map", None)
            if danger is not None and self.options.danger_map_max_fps > 0 and now >= self._next_danger:
                self._next_danger = now + 1.0 / self.options.danger_map_max_fps
                self.store.put_danger_map(self.cam_id, danger)
            # The frame of a new incident is always published, so /frame.jpg shows what raised it.
            new_incident = any(a.update == 0 for a in alerts)
            if self.options.jpeg_max_fps > 0 and (now >= self._next_jpeg or new_incident):
                self._next_jpeg = now + 1.0 / self.options.jpeg_max_fps
                annotated = getattr(result, "annotated", None)
                draw = getattr(self.processor, "annotate", None)
                if annotated is None and draw is not None:
                    annotated = self._draw(draw, image, result)
                ok, buf = cv2.imencode(
                    ".jpg",
                    annotated if annotated is not None else image,
                    [cv2.IMWRITE_JPEG_QUALITY, self.options.jpeg_quality],
                )
                if ok:
                    self.store.put_frame_jpeg(self.cam_id, buf.tobytes())
                    stats.jpegs += 1
        except REDIS_ERRORS as err:
            self.gate.failed(err)
            stats.states_unpublished += 1
            return
        self.gate.succeeded()

    def _record_metrics(self, age_s: float, publish_s: float, result: Any) -> None:
        """Prometheus counters in Redis: frames, newly dropped frames, per-stage seconds."""
        record = getattr(self.store, "record_frame", None)
        if record is None:
            return
        dropped = self.source.status().dropped if self.source is not None else 0
        new_drops, self._dropped_reported = max(0, dropped - self._dropped_reported), dropped
        stages = {"process": (self.stats.process_ms or 0.0) / 1000.0, "publish": publish_s, "frame_age": age_s}
        timing_ms = getattr(result, "timing_ms", None)  # the pipeline's own stages
        if isinstance(timing_ms, dict):
            stages.update({str(k): float(v) / 1000.0 for k, v in timing_ms.items() if isinstance(v, int | float)})
        record(self.cam_id, frames=1, dropped=new_drops, stage_seconds=stages)

    def _draw(self, draw: Callable[[np.ndarray, Any], np.ndarray], image: np.ndarray, result: Any) -> np.ndarray:
        try:
            return draw(image, result)
        except Exception:  # a drawing bug must not cost the frame: publish it plain
            log.exception("camera %s: annotating the frame failed", self.cam_id)
            return image

    def _fps(self) -> float:
        times = self._proc_times
        if len(times) < 2 or time.monotonic() - times[-1] > 2.0:
            return 0.0
        span = times[-1] - times[0]
        return (len(times) - 1) / span if span > 0 else 0.0

    def status(self, final: bool = False) -> CameraStatus:
        src = self.source.status() if self.source is not None else None
        error = self.error
        if src is not None and src.state not in ("online",) and error is None:
            error = f"source {src.state}" + (f": {src.last_error}" if src.last_error else "")
        return CameraStatus(
            online=not final and src is not None and src.state == "online" and self.processor is not None,
            fps=round(self._fps(), 3),
            frames=self.stats.frames,
            dropped_frames=src.dropped if src is not None else 0,
            last_frame_at=self.stats.last_frame_at,
            frame_age_ms=None if self.stats.frame_age_ms is None else round(self.stats.frame_age_ms, 2),
            worker=self.options.worker_id,
            error=(self.error or "worker stopped") if final else error,
        )

    def _publish_status(self, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now < self._next_status:
            return
        self._next_status = now + self.options.status_interval_s
        if final and (self.deleted or self.lost):
            return
        status = self.status(final)
        self._redis(lambda: self.store.put_status(self.cam_id, status))


class Worker:
    """Leases + camera runners.  ``run()`` blocks until ``stop`` is set, then shuts down cleanly."""

    def __init__(
        self,
        store: Any,
        factory: PipelineFactory | None = None,
        options: WorkerOptions | None = None,
        lease_store: Any = None,
    ) -> None:
        self.store = store
        self.factory = factory or default_pipeline_factory
        self.options = options or WorkerOptions()
        self.gate = RedisGate(self.options.redis_retry_initial_s, self.options.redis_retry_max_s)
        self.outbox = AlertOutbox(self.options.alert_outbox_max)
        self.leases = LeaseManager(
            lease_store if lease_store is not None else store,
            self.options.worker_id,
            self.options.lease_ttl_s,
            self.options.max_cameras,
            before_release=self._stop_runner,
        )
        self.runners: dict[str, CameraRunner] = {}
        self.stop_event = threading.Event()

    @property
    def worker_id(self) -> str:
        return self.options.worker_id

    def _stop_runner(self, cam: str, lost: bool = False) -> None:
        runner = self.runners.pop(cam, None)
        if runner is not None:
            log.info("worker %s: stopping camera %s", self.worker_id, cam)
            runner.lost = lost  # another worker owns it now: do not overwrite its status
            runner.stop()

    def _reconcile(self, owned: set[str]) -> None:
        for cam in sorted(set(self.runners) - owned):
            self._stop_runner(cam, lost=True)
        for cam, runner in list(self.runners.items()):
            if not runner.alive() and not self.stop_event.is_set():
                if runner.deleted:
                    continue  # the lease loop drops it on its next tick
                log.warning("worker %s: camera %s runner had stopped; restarting it", self.worker_id, cam)
                runner.stop()
                del self.runners[cam]
        for cam in sorted(owned - set(self.runners)):
            log.info("worker %s: starting camera %s", self.worker_id, cam)
            self.runners[cam] = CameraRunner(
                cam, self.store, self.factory, self.options, self.gate, self.outbox
            ).start()

    def run(self) -> None:
        log.info("worker %s: started (lease TTL %.1f s)", self.worker_id, self.options.lease_ttl_s)
        try:
            while not self.stop_event.is_set():
                owned = self.leases.tick()
                self._reconcile(owned)
                if len(self.outbox) and self.gate.allowed():
                    with contextlib.suppress(*REDIS_ERRORS):
                        self.outbox.flush(self.store)  # idle cameras must not keep alerts waiting
                self.stop_event.wait(self.leases.renew_interval_s)
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop readers and runners, publish the last alerts and offline status, give the leases back."""
        self.stop_event.set()
        for runner in self.runners.values():  # all at once: a stalled stream's read may take its timeout
            runner._stop.set()
            if runner.source is not None:
                runner.source.request_stop()
        for runner in self.runners.values():
            runner.stop()
        self.runners.clear()
        try:
            self.outbox.flush(self.store)
        except REDIS_ERRORS as err:
            log.error(
                "worker %s: %d alert(s) could not reach Redis before exit: %s", self.worker_id, len(self.outbox), err
            )
        self.leases.release_all()
        with contextlib.suppress(*REDIS_ERRORS, AttributeError):
            self.leases.store.remove_worker(self.worker_id)
        log.info("worker %s: stopped", self.worker_id)

    def snapshot(self) -> dict[str, Any]:
        """Counters for logs / metrics: per camera and for the whole worker."""
        cams = {}
        for cam, r in self.runners.items():
            src = r.source.status() if r.source is not None else None
            cams[cam] = {
                "frames": r.stats.frames,
                "dropped": src.dropped if src else 0,
                "reconnects": src.reconnects if src else 0,
                "alerts": r.stats.alerts,
                "process_errors": r.stats.process_errors,
                "rebuilds": r.stats.rebuilds,
                "frame_age_ms": r.stats.frame_age_ms,
                "process_ms": r.stats.process_ms,
                "version": r.version,
                "source_state": src.state if src else None,
            }
        return {
            "worker": self.worker_id,
            "cameras": cams,
            "alerts_pending": len(self.outbox),
            "alerts_published": self.outbox.published,
            "alerts_overflowed": self.outbox.overflowed,
            "redis_up": self.gate.up,
            "redis_outages": self.gate.outages,
        }


def redis_client(url: str) -> Any:
    """A client with short timeouts: a dead Redis must cost a camera thread milliseconds, not seconds."""
    import redis
    from redis.backoff import NoBackoff
    from redis.retry import Retry

    return redis.Redis.from_url(
        url, socket_timeout=2.0, socket_connect_timeout=1.0, retry=Retry(NoBackoff(), 1), health_check_interval=0
    )


def run_worker(
    settings: Any,
    *,
    factory: PipelineFactory | None = None,
    options: WorkerOptions | None = None,
    stop: threading.Event | None = None,
    install_signal_handlers: bool = True,
) -> Worker:
    """Run a worker against ``settings.redis_url`` (or the embedded Redis) until SIGTERM/SIGINT or ``stop``.

    Returns the (stopped) :class:`Worker` so callers can read its counters.
    """
    from service.redis_server import redis_for
    from workers.store_adapter import make_store

    if options is not None and options.cv_threads is not None:
        cv2.setNumThreads(options.cv_threads)
    with redis_for(settings) as url:
        store = make_store(redis_client(url), settings)
        worker = Worker(store, factory, options or options_from_settings(settings))
        if stop is not None:
            threading.Thread(target=lambda: (stop.wait(), worker.stop_event.set()), daemon=True).start()
        previous: dict[int, Any] = {}
        if install_signal_handlers and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, lambda *_: worker.stop_event.set())
        try:
            worker.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    return worker
