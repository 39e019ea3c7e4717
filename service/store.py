"""The Redis layer: the ONE module that knows every key and payload (DESIGN.md "Service").

Keys (``P`` = the prefix, ``cc`` by default; ``{...}`` is a Redis Cluster hash tag, so every key of a
camera lives on one shard and the per-camera transactions below stay single-slot):

======================================  ==========  ==============================================
key                                     type        content
======================================  ==========  ==============================================
``P:cameras``                           set         camera ids
``P:{cam:ID}:config``                   string      `CameraConfig` JSON
``P:{cam:ID}:version``                  int         bumped on every config change (and on delete)
``P:changes`` (pub/sub channel)         --          ``"ID:version"`` published on every change
``P:{cam:ID}:states``                   stream      field ``s``: `FrameState` JSON, MAXLEN ~
``P:{cam:ID}:latest``                   string      latest `FrameState` JSON, TTL
``P:{cam:ID}:danger``                   string      latest danger map JSON, TTL
``P:{cam:ID}:frame``                    hash        ``jpeg`` (bytes), ``seq``, ``t``; TTL
``P:{cam:ID}:status``                   string      `CameraStatus` JSON
``P:{cam:ID}:lease``                    string      owning worker id, PX = lease time
``P:{cam:ID}:alerts``                   stream      field ``a``: `Alert` JSON, ``type``; MAXLEN ~
``P:{cam:ID}:hotspots``                 zset        member ``"ix,iy"`` -> accumulated score
``P:{cam:ID}:hotspots:meta``            hash        ``cell_m``
``P:{cam:ID}:metrics``                  hash        counters written by workers (frames, drops, stages)
``P:{alerts}:all``                      stream      every camera's alerts: ``a``, ``cam``, ``type``
``P:{webhooks}:registry``               hash        webhook id -> `WebhookConfig` JSON
``P:{webhooks}:retry``                  zset        ``"wid|stream_id"`` -> due time (unix s)
``P:{webhooks}:pending``                hash        same member -> retry payload JSON
``P:{webhooks}:metrics``                hash        delivery counters
``P:{wh:ID}:deliveries``                stream      field ``d``: `DeliveryRecord` JSON, MAXLEN ~
``P:apikeys``                           hash        sha256(key) -> {name, role} (API-managed keys)
``P:workers``                           zset        worker id -> presence expiry (Redis server time, ms)
======================================  ==========  ==============================================

Cross-camera alerts (``/ws/alerts``, ``GET /alerts`` without a camera, the webhook dispatcher)
read ``P:{alerts}:all``, one stream on one shard: multi-key XREAD across cameras would be
cross-slot in a cluster, and alerts are rare next to frames, so one fan-in stream is cheap.
`publish_alert` XADDs there first (Redis picks the id) and then into the camera's own stream
**with the same id**, so one cursor names an alert in both, and resume ids are the same
whichever stream a client reads.  Both writes happen before `publish_alert` returns, i.e.
before any WebSocket client or webhook can be told.  (Should the second write fail, the alert
is still delivered from the global stream; only the per-camera history misses it.)

All payloads are compact JSON (pydantic ``model_dump_json``).  The client must be created with
``decode_responses=False`` (JPEG frames are bytes).

`Store` uses a sync ``redis.Redis`` (workers), `AsyncStore` a ``redis.asyncio.Redis`` (the API).
Both share the key names, payload codecs and every command sequence: an operation is written once
as a function that queues commands onto a pipeline and returns a parser of the pipeline's results;
the two classes only differ in how they run the pipeline.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel

from service.camera_config import CameraConfig, CameraStatus, check_camera_id
from service.schemas import Alert, FrameState
from service.webhooks import DeliveryRecord, WebhookConfig

T = TypeVar("T")
Parser = Callable[[list[Any]], T]

# Histogram buckets (seconds) for per-stage latency; workers count into the first bucket >= value.
STAGE_BUCKETS: tuple[float, ...] = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)

_CLAIM_LUA = """
local v = redis.call('GET', KEYS[1])
if not v then redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2]) return 1 end
if v == ARGV[1] then redis.call('PEXPIRE', KEYS[1], ARGV[2]) return 1 end
return 0
"""
_RENEW_LUA = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end
return 0
"""
_RELEASE_LUA = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""
# Claim due webhook retries: push each due member's due time forward by a lease, so that a
# dispatcher dying mid-delivery leaves the retry to be picked up again when the lease runs out.
_CLAIM_RETRIES_LUA = """
local due = redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', ARGV[1], 'LIMIT', 0, tonumber(ARGV[3]))
local out = {}
for _, m in ipairs(due) do
  local p = redis.call('HGET', KEYS[2], m)
  if p then
    redis.call('ZADD', KEYS[1], ARGV[2], m)
    table.insert(out, m)
    table.insert(out, p)
  else
    redis.call('ZREM', KEYS[1], m)
  end
end
return out
"""


def _s(v: Any) -> str:
    return v.decode() if isinstance(v, bytes | bytearray) else str(v)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, BaseModel):
        return o.model_dump(mode="json")
    raise TypeError(f"cannot store {type(o).__name__} as JSON")


def dumps(obj: Any) -> bytes:
    """Compact JSON (numpy arrays allowed; NaN/inf become null so every reader can parse it)."""
    if isinstance(obj, BaseModel):
        return obj.model_dump_json(by_alias=True).encode()
    return json.dumps(_nan_to_none(obj), separators=(",", ":"), default=_json_default, allow_nan=False).encode()


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    return obj


def parse_id(stream_id: str) -> tuple[int, int]:
    """``"1700000000000-3"`` -> (1700000000000, 3); raises ValueError on anything else."""
    ms, sep, seq = stream_id.partition("-")
    if not ms.isdigit() or (sep and not seq.isdigit()):
        raise ValueError(f"invalid stream id {stream_id!r}: expected '<milliseconds>-<sequence>', e.g. '0-0'")
    return int(ms), int(seq or 0)


def since_to_id(since: str | float) -> str:
    """A resume point: a stream id, or unix seconds (alerts stored at or after that time)."""
    if isinstance(since, float | int):
        if not math.isfinite(since):
            raise ValueError(f"invalid 'since' {since!r}: expected finite unix seconds or a stream id")
        return f"{max(0, int(since * 1000) - 1)}-{2**63 - 1}" if since > 0 else "0-0"
    text = str(since).strip()
    if "-" in text or text == "0":
        parse_id(text)
        return text if "-" in text else "0-0"
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(f"invalid 'since' {since!r}: expected a stream id like '1700000000000-0' or unix seconds")
    return since_to_id(value)


def _entries(raw: Any) -> list[tuple[str, dict[str, bytes]]]:
    # A pending entry trimmed from its stream comes back with no fields (None).
    return [(_s(i), {_s(k): v for k, v in (f or {}).items()}) for i, f in (raw or [])]


class Keys:
    """Key names (pure)."""

    def __init__(self, prefix: str = "cc") -> None:
        if any(c in prefix for c in "{} "):
            raise ValueError(f"invalid Redis key prefix {prefix!r}: no braces or spaces")
        self.p = prefix

    def cam(self, cam_id: str, what: str) -> str:
        return f"{self.p}:{{cam:{cam_id}}}:{what}"

    @property
    def cameras(self) -> str:
        return f"{self.p}:cameras"

    @property
    def changes(self) -> str:
        return f"{self.p}:changes"

    @property
    def alerts(self) -> str:
        return f"{self.p}:{{alerts}}:all"

    def wh(self, what: str) -> str:
        return f"{self.p}:{{webhooks}}:{what}"

    def deliveries(self, webhook_id: str) -> str:
        return f"{self.p}:{{wh:{webhook_id}}}:deliveries"

    @property
    def apikeys(self) -> str:
        return f"{self.p}:apikeys"

    @property
    def workers(self) -> str:
        return f"{self.p}:workers"


class _Ops:
    """Key names, payload codecs and every command sequence, shared by `Store` and `AsyncStore`."""

    def __init__(
        self,
        client: Any,
        *,
        prefix: str = "cc",
        state_maxlen: int = 3000,
        alert_maxlen: int = 10000,
        global_alert_maxlen: int = 100000,
        latest_ttl_s: float = 30.0,
        status_stale_s: float = 10.0,
        delivery_maxlen: int = 1000,
    ) -> None:
        self.client = client
        self.keys = Keys(prefix)
        self.state_maxlen = state_maxlen
        self.alert_maxlen = alert_maxlen
        self.global_alert_maxlen = global_alert_maxlen
        self.latest_ttl_ms = max(1, int(latest_ttl_s * 1000))
        self.status_stale_s = status_stale_s
        self.delivery_maxlen = delivery_maxlen

    @classmethod
    def from_settings(cls, client: Any, settings: Any) -> Any:
        return cls(
            client,
            prefix=settings.redis_prefix,
            state_maxlen=settings.state_stream_maxlen,
            alert_maxlen=settings.alert_stream_maxlen,
            global_alert_maxlen=settings.global_alert_stream_maxlen,
            latest_ttl_s=settings.latest_ttl_s,
            status_stale_s=settings.status_stale_s,
        )

    # ---------------------------------------------------------------- cameras
    def _put_camera(self, p: Any, cam_id: str, cfg: CameraConfig) -> Parser[int]:
        check_camera_id(cam_id)
        k = self.keys
        p.set(k.cam(cam_id, "config"), dumps(cfg))
        p.incr(k.cam(cam_id, "version"))
        return lambda r: int(r[1])

    def _after_camera_change(self, p: Any, cam_id: str, version: int, present: bool) -> Parser[None]:
        # The index set and the channel are not in the camera's slot, so they are a second step.
        (p.sadd if present else p.srem)(self.keys.cameras, cam_id)
        p.publish(self.keys.changes, f"{cam_id}:{version}")
        return lambda r: None

    def _get_camera(self, p: Any, cam_id: str) -> Parser[tuple[CameraConfig, int] | None]:
        check_camera_id(cam_id)
        p.get(self.keys.cam(cam_id, "config"))
        p.get(self.keys.cam(cam_id, "version"))

        def parse(r: list[Any]) -> tuple[CameraConfig, int] | None:
            if r[0] is None:
                return None
            return CameraConfig.model_validate_json(r[0]), int(r[1] or 0)

        return parse

    def _delete_camera(self, p: Any, cam_id: str) -> Parser[tuple[bool, int]]:
        check_camera_id(cam_id)
        k = self.keys
        p.delete(k.cam(cam_id, "config"))
        p.incr(k.cam(cam_id, "version"))  # kept: a worker polling the version sees the deletion
        p.delete(
            k.cam(cam_id, "latest"),
            k.cam(cam_id, "danger"),
            k.cam(cam_id, "frame"),
            k.cam(cam_id, "status"),
            k.cam(cam_id, "states"),
        )
        return lambda r: (bool(r[0]), int(r[1]))

    def _camera_version(self, p: Any, cam_id: str) -> Parser[int]:
        p.get(self.keys.cam(cam_id, "version"))
        return lambda r: int(r[0] or 0)

    def _camera_ids(self, p: Any) -> Parser[list[str]]:
        p.smembers(self.keys.cameras)
        return lambda r: sorted(_s(x) for x in r[0])

    def _get_cameras(self, p: Any, ids: Sequence[str]) -> Parser[list[tuple[str, CameraConfig, int]]]:
        for cam_id in ids:
            p.get(self.keys.cam(cam_id, "config"))
            p.get(self.keys.cam(cam_id, "version"))

        def parse(r: list[Any]) -> list[tuple[str, CameraConfig, int]]:
            out = []
            for i, cam_id in enumerate(ids):
                if r[2 * i] is not None:
                    out.append((cam_id, CameraConfig.model_validate_json(r[2 * i]), int(r[2 * i + 1] or 0)))
            return out

        return parse

    # ---------------------------------------------------------------- live state
    def _publish_state(self, p: Any, cam_id: str, state: FrameState) -> Parser[str]:
        k = self.keys
        body = dumps(state)
        p.xadd(k.cam(cam_id, "states"), {"s": body}, maxlen=self.state_maxlen, approximate=True)
        p.set(k.cam(cam_id, "latest"), body, px=self.latest_ttl_ms)
        return lambda r: _s(r[0])

    def _latest_state_raw(self, p: Any, cam_id: str) -> Parser[bytes | None]:
        p.get(self.keys.cam(cam_id, "latest"))
        return lambda r: None if r[0] is None else bytes(r[0])

    def _camera_exists(self, p: Any, cam_id: str) -> Parser[bool]:
        p.exists(self.keys.cam(check_camera_id(cam_id), "config"))
        return lambda r: bool(r[0])

    def _latest_state(self, p: Any, cam_id: str) -> Parser[FrameState | None]:
        p.get(self.keys.cam(cam_id, "latest"))
        return lambda r: None if r[0] is None else FrameState.model_validate_json(r[0])

    def _put_danger_map(self, p: Any, cam_id: str, data: Mapping[str, Any] | BaseModel) -> Parser[None]:
        p.set(self.keys.cam(cam_id, "danger"), dumps(data), px=self.latest_ttl_ms)
        return lambda r: None

    def _get_danger_map(self, p: Any, cam_id: str) -> Parser[dict[str, Any] | None]:
        p.get(self.keys.cam(cam_id, "danger"))
        return lambda r: None if r[0] is None else json.loads(r[0])

    def _put_frame_jpeg(self, p: Any, cam_id: str, jpeg: bytes, t: float | None) -> Parser[int]:
        key = self.keys.cam(cam_id, "frame")
        p.hset(key, mapping={"jpeg": jpeg, "t": repr(time.time() if t is None else float(t))})
        p.hincrby(key, "seq", 1)
        p.pexpire(key, self.latest_ttl_ms)
        return lambda r: int(r[1])

    def _get_frame_jpeg(self, p: Any, cam_id: str) -> Parser[bytes | None]:
        p.hget(self.keys.cam(cam_id, "frame"), "jpeg")
        return lambda r: None if r[0] is None else bytes(r[0])

    def _frame_seq(self, p: Any, cam_id: str) -> Parser[int]:
        p.hget(self.keys.cam(cam_id, "frame"), "seq")
        return lambda r: int(r[0] or 0)

    def _put_status(self, p: Any, cam_id: str, status: CameraStatus) -> Parser[None]:
        p.set(self.keys.cam(cam_id, "status"), dumps(status))
        return lambda r: None

    def _get_status(self, p: Any, cam_id: str) -> Parser[CameraStatus | None]:
        p.get(self.keys.cam(cam_id, "status"))

        def parse(r: list[Any]) -> CameraStatus | None:
            if r[0] is None:
                return None
            st = CameraStatus.model_validate_json(r[0])
            if st.online and time.time() - st.updated_at > self.status_stale_s:
                # The worker stopped reporting: whatever it last said, the camera is not live now.
                st = st.model_copy(update={"online": False, "error": st.error or "no report from a worker"})
            return st

        return parse

    # ---------------------------------------------------------------- leases
    def _claim(self, p: Any, cam_id: str, worker_id: str, ttl_ms: int) -> Parser[bool]:
        p.eval(_CLAIM_LUA, 1, self.keys.cam(cam_id, "lease"), worker_id, int(ttl_ms))
        return lambda r: bool(r[0])

    def _renew(self, p: Any, cam_id: str, worker_id: str, ttl_ms: int) -> Parser[bool]:
        p.eval(_RENEW_LUA, 1, self.keys.cam(cam_id, "lease"), worker_id, int(ttl_ms))
        return lambda r: bool(r[0])

    def _release(self, p: Any, cam_id: str, worker_id: str) -> Parser[bool]:
        p.eval(_RELEASE_LUA, 1, self.keys.cam(cam_id, "lease"), worker_id)
        return lambda r: bool(r[0])

    def _lease_owner(self, p: Any, cam_id: str) -> Parser[str | None]:
        p.get(self.keys.cam(cam_id, "lease"))
        return lambda r: None if r[0] is None else _s(r[0])

    # ---------------------------------------------------------------- alerts
    def _fill_alert(self, cam_id: str, alert: Alert, cfg: CameraConfig | None) -> Alert:
        upd: dict[str, Any] = {"camera": cam_id}
        if cfg is not None:
            if alert.camera_name is None:
                upd["camera_name"] = cfg.name or cam_id
            if alert.camera_location is None:
                upd["camera_location"] = cfg.location.model_dump()
        return alert.model_copy(update=upd)

    def _publish_alert_global(self, p: Any, cam_id: str, alert: Alert) -> Parser[str]:
        p.xadd(
            self.keys.alerts,
            {"a": dumps(alert), "cam": cam_id, "type": alert.type},
            maxlen=self.global_alert_maxlen,
            approximate=True,
        )
        return lambda r: _s(r[0])

    def _publish_alert_camera(self, p: Any, cam_id: str, alert: Alert, stream_id: str) -> Parser[None]:
        p.xadd(
            self.keys.cam(cam_id, "alerts"),
            {"a": dumps(alert), "type": alert.type},
            id=stream_id,
            maxlen=self.alert_maxlen,
            approximate=True,
        )
        p.hincrby(self.keys.cam(cam_id, "metrics"), f"alerts_total:{alert.type}", 1)
        return lambda r: None

    def alert_key(self, camera: str | None) -> str:
        return self.keys.alerts if camera is None else self.keys.cam(check_camera_id(camera), "alerts")

    def state_key(self, cam_id: str) -> str:
        return self.keys.cam(check_camera_id(cam_id), "states")

    @staticmethod
    def decode_alert(fields: Mapping[str, bytes]) -> Alert:
        return Alert.model_validate_json(fields["a"])

    @staticmethod
    def decode_state(fields: Mapping[str, bytes]) -> FrameState:
        return FrameState.model_validate_json(fields["s"])

    def _range(self, p: Any, key: str, lo: str, hi: str, count: int, reverse: bool) -> Parser[list]:
        if reverse:
            p.xrevrange(key, max=hi, min=lo, count=count)
        else:
            p.xrange(key, min=lo, max=hi, count=count)
        return lambda r: _entries(r[0])

    def _read_after(self, p: Any, key: str, last_id: str, count: int) -> Parser[list]:
        p.xrange(key, min=f"({last_id}" if last_id not in ("0", "0-0") else "-", max="+", count=count)
        return lambda r: _entries(r[0])

    def _last_id(self, p: Any, key: str) -> Parser[str]:
        p.xrevrange(key, max="+", min="-", count=1)
        return lambda r: _entries(r[0])[0][0] if r[0] else "0-0"

    @staticmethod
    def _page_bounds(since: str | None, before: str | None) -> tuple[str, str, bool]:
        if since is not None:
            lo = since_to_id(since)
            return (f"({lo}" if lo != "0-0" else "-"), "+", False
        if before is not None:
            parse_id(before)
            return "-", f"({before}", True
        return "-", "+", True

    @staticmethod
    def _take(
        entries: list[tuple[str, dict[str, bytes]]], types: set[str] | None, out: list[tuple[str, Alert]], limit: int
    ) -> str | None:
        """Append matching alerts to ``out``; the id of the one that filled the page, else None."""
        for sid, f in entries:
            if types is not None and _s(f.get("type", b"")) not in types:
                continue
            out.append((sid, Alert.model_validate_json(f["a"])))
            if len(out) >= limit:
                return sid
        return None

    # ---------------------------------------------------------------- hot spots
    def _add_hotspots(
        self, p: Any, cam_id: str, cells: Iterable[Sequence[float]], cell_m: float | None
    ) -> Parser[None]:
        key = self.keys.cam(cam_id, "hotspots")
        for c in cells:
            weight = float(c[2]) if len(c) > 2 else 1.0
            p.zincrby(key, weight, f"{int(c[0])},{int(c[1])}")
        if cell_m is not None:
            p.hset(self.keys.cam(cam_id, "hotspots:meta"), "cell_m", repr(float(cell_m)))
        return lambda r: None

    def _hotspots(self, p: Any, cam_id: str, top: int) -> Parser[dict[str, Any]]:
        p.zrevrange(self.keys.cam(cam_id, "hotspots"), 0, max(0, top - 1), withscores=True)
        p.hget(self.keys.cam(cam_id, "hotspots:meta"), "cell_m")

        def parse(r: list[Any]) -> dict[str, Any]:
            cell_m = float(r[1]) if r[1] is not None else None
            cells = []
            for member, score in r[0]:
                ix, iy = (int(v) for v in _s(member).split(","))
                cell: dict[str, Any] = {"ix": ix, "iy": iy, "score": float(score)}
                if cell_m is not None:
                    cell["x_m"], cell["y_m"] = (ix + 0.5) * cell_m, (iy + 0.5) * cell_m
                cells.append(cell)
            return {"cell_m": cell_m, "cells": cells}

        return parse

    # ---------------------------------------------------------------- metrics
    def _record_frame(
        self, p: Any, cam_id: str, frames: int, dropped: int, stage_seconds: Mapping[str, float] | None
    ) -> Parser[None]:
        key = self.keys.cam(cam_id, "metrics")
        if frames:
            p.hincrby(key, "frames_total", int(frames))
        if dropped:
            p.hincrby(key, "frames_dropped_total", int(dropped))
        for stage, sec in (stage_seconds or {}).items():
            idx = int(np.searchsorted(STAGE_BUCKETS, sec))
            le = repr(STAGE_BUCKETS[idx]) if idx < len(STAGE_BUCKETS) else "+Inf"
            p.hincrbyfloat(key, f"stage_seconds_sum:{stage}", float(sec))
            p.hincrby(key, f"stage_seconds_count:{stage}", 1)
            p.hincrby(key, f"stage_seconds_bucket:{stage}:{le}", 1)
        return lambda r: None

    def _metrics(self, p: Any, cam_id: str) -> Parser[dict[str, float]]:
        p.hgetall(self.keys.cam(cam_id, "metrics"))
        return lambda r: {_s(k): float(v) for k, v in r[0].items()}

    def _incr_webhook_metric(self, p: Any, name: str, n: int) -> Parser[None]:
        p.hincrby(self.keys.wh("metrics"), name, n)
        return lambda r: None

    def _webhook_metrics(self, p: Any) -> Parser[dict[str, float]]:
        p.hgetall(self.keys.wh("metrics"))
        return lambda r: {_s(k): float(v) for k, v in r[0].items()}

    # ---------------------------------------------------------------- webhooks
    def _put_webhook(self, p: Any, wh: WebhookConfig) -> Parser[None]:
        p.hset(self.keys.wh("registry"), wh.id, dumps(wh))
        return lambda r: None

    def _list_webhooks(self, p: Any) -> Parser[list[WebhookConfig]]:
        p.hgetall(self.keys.wh("registry"))
        return lambda r: sorted(
            (WebhookConfig.model_validate_json(v) for v in r[0].values()), key=lambda w: (w.created_at, w.id)
        )

    def _get_webhook(self, p: Any, webhook_id: str) -> Parser[WebhookConfig | None]:
        p.hget(self.keys.wh("registry"), webhook_id)
        return lambda r: None if r[0] is None else WebhookConfig.model_validate_json(r[0])

    def _delete_webhook(self, p: Any, webhook_id: str) -> Parser[bool]:
        p.hdel(self.keys.wh("registry"), webhook_id)
        p.delete(self.keys.deliveries(webhook_id))
        return lambda r: bool(r[0])

    def _log_delivery(self, p: Any, webhook_id: str, rec: DeliveryRecord) -> Parser[None]:
        p.xadd(self.keys.deliveries(webhook_id), {"d": dumps(rec)}, maxlen=self.delivery_maxlen, approximate=True)
        return lambda r: None

    def _deliveries(self, p: Any, webhook_id: str, limit: int) -> Parser[list[DeliveryRecord]]:
        p.xrevrange(self.keys.deliveries(webhook_id), count=limit)
        return lambda r: [DeliveryRecord.model_validate_json(f["d"]) for _, f in _entries(r[0])]

    def _schedule_retry(self, p: Any, member: str, payload: Mapping[str, Any], due: float) -> Parser[None]:
        p.hset(self.keys.wh("pending"), member, dumps(payload))
        p.zadd(self.keys.wh("retry"), {member: due})
        return lambda r: None

    def _finish_retry(self, p: Any, member: str) -> Parser[None]:
        p.zrem(self.keys.wh("retry"), member)
        p.hdel(self.keys.wh("pending"), member)
        return lambda r: None

    def _claim_retries(self, p: Any, now: float, lease_s: float, n: int) -> Parser[list[tuple[str, dict[str, Any]]]]:
        p.eval(_CLAIM_RETRIES_LUA, 2, self.keys.wh("retry"), self.keys.wh("pending"), repr(now), repr(now + lease_s), n)

        def parse(r: list[Any]) -> list[tuple[str, dict[str, Any]]]:
            flat = r[0] or []
            return [(_s(flat[i]), json.loads(flat[i + 1])) for i in range(0, len(flat), 2)]

        return parse

    def _retry_count(self, p: Any) -> Parser[int]:
        p.zcard(self.keys.wh("retry"))
        return lambda r: int(r[0])

    # ---------------------------------------------------------------- API keys
    @staticmethod
    def key_hash(key: str) -> str:
        return hashlib.sha256(key.encode()).hexdigest()

    def _put_api_key(self, p: Any, key: str, name: str, role: str) -> Parser[None]:
        p.hset(self.keys.apikeys, self.key_hash(key), json.dumps({"name": name, "role": role}))
        return lambda r: None

    def _lookup_api_key(self, p: Any, key: str) -> Parser[dict[str, str] | None]:
        p.hget(self.keys.apikeys, self.key_hash(key))
        return lambda r: None if r[0] is None else json.loads(r[0])

    def _list_api_keys(self, p: Any) -> Parser[list[dict[str, str]]]:
        p.hgetall(self.keys.apikeys)
        return lambda r: sorted((json.loads(v) for v in r[0].values()), key=lambda d: d["name"])

    def _count_api_keys(self, p: Any) -> Parser[int]:
        p.hlen(self.keys.apikeys)
        return lambda r: int(r[0])


def _group_exists_error(err: Exception) -> bool:
    return "BUSYGROUP" in str(err)


class Store(_Ops):
    """Sync store (workers, CLI, tests): ``Store(redis.Redis.from_url(url))``."""

    def _run(self, build: Callable[..., Parser[T]], *args: Any, transaction: bool = False) -> T:
        pipe = self.client.pipeline(transaction=transaction)
        parse = build(pipe, *args)
        return parse(pipe.execute())

    def ping(self) -> bool:
        return bool(self.client.ping())

    # cameras
    def put_camera(self, cam_id: str, cfg: CameraConfig) -> int:
        version = self._run(self._put_camera, cam_id, cfg, transaction=True)
        self._run(self._after_camera_change, cam_id, version, True)
        return version

    def get_camera(self, cam_id: str) -> tuple[CameraConfig, int] | None:
        return self._run(self._get_camera, cam_id)

    def delete_camera(self, cam_id: str) -> bool:
        existed, version = self._run(self._delete_camera, cam_id, transaction=True)
        self._run(self._after_camera_change, cam_id, version, False)
        return existed

    def camera_version(self, cam_id: str) -> int:
        return self._run(self._camera_version, cam_id)

    def list_cameras(self) -> list[tuple[str, CameraConfig, int]]:
        return self._run(self._get_cameras, self._run(self._camera_ids))

    def camera_ids(self) -> list[str]:
        return self._run(self._camera_ids)

    def subscribe_changes(self) -> Any:
        """A pub/sub subscribed to camera changes (messages ``"ID:version"``)."""
        ps = self.client.pubsub(ignore_subscribe_messages=True)
        ps.subscribe(self.keys.changes)
        return ps

    # live state
    def publish_state(self, cam_id: str, state: FrameState) -> str:
        return self._run(self._publish_state, cam_id, state)

    def latest_state(self, cam_id: str) -> FrameState | None:
        return self._run(self._latest_state, cam_id)

    def put_danger_map(self, cam_id: str, data: Mapping[str, Any] | BaseModel) -> None:
        self._run(self._put_danger_map, cam_id, data)

    def get_danger_map(self, cam_id: str) -> dict[str, Any] | None:
        return self._run(self._get_danger_map, cam_id)

    def put_frame_jpeg(self, cam_id: str, jpeg: bytes, t: float | None = None) -> int:
        return self._run(self._put_frame_jpeg, cam_id, jpeg, t, transaction=True)

    def get_frame_jpeg(self, cam_id: str) -> bytes | None:
        return self._run(self._get_frame_jpeg, cam_id)

    def put_status(self, cam_id: str, status: CameraStatus) -> None:
        self._run(self._put_status, cam_id, status)

    def get_status(self, cam_id: str) -> CameraStatus | None:
        return self._run(self._get_status, cam_id)

    def record_frame(
        self, cam_id: str, frames: int = 1, dropped: int = 0, stage_seconds: Mapping[str, float] | None = None
    ) -> None:
        """Count frames, dropped frames and per-stage latency (seconds) for ``/metrics``."""
        self._run(self._record_frame, cam_id, frames, dropped, stage_seconds)

    def metrics(self, cam_id: str) -> dict[str, float]:
        return self._run(self._metrics, cam_id)

    # leases
    def claim_camera(self, cam_id: str, worker_id: str, ttl_ms: int) -> bool:
        """Take the camera if free (or already ours, then renewed)."""
        return self._run(self._claim, cam_id, worker_id, ttl_ms)

    def renew_lease(self, cam_id: str, worker_id: str, ttl_ms: int) -> bool:
        """Extend our lease; False when it is no longer ours (expired and taken, or released)."""
        return self._run(self._renew, cam_id, worker_id, ttl_ms)

    def release_lease(self, cam_id: str, worker_id: str) -> bool:
        return self._run(self._release, cam_id, worker_id)

    def lease_owner(self, cam_id: str) -> str | None:
        return self._run(self._lease_owner, cam_id)

    # alerts
    def publish_alert(self, cam_id: str, alert: Alert) -> str:
        """Store the alert (global stream, then the camera's, same id); returns its stream id."""
        found = self.get_camera(cam_id)
        alert = self._fill_alert(cam_id, alert, found[0] if found else None)
        sid = self._run(self._publish_alert_global, cam_id, alert)
        self._run(self._publish_alert_camera, cam_id, alert, sid)
        return sid

    def read_alerts(
        self,
        camera: str | None = None,
        types: Iterable[str] | None = None,
        since: str | float | None = None,
        before: str | None = None,
        limit: int = 100,
        max_scan: int = 20000,
    ) -> tuple[list[tuple[str, Alert]], str | None]:
        """One page of alerts and the cursor of the next page (None at the end).

        With ``since`` (exclusive id, or unix seconds) the page is oldest first and the next page
        is ``since=<cursor>``; otherwise newest first, continued with ``before=<cursor>``.
        """
        key = self.alert_key(camera)
        lo, hi, rev = self._page_bounds(since, before)
        tset = set(types) if types else None
        out: list[tuple[str, Alert]] = []
        scanned, batch, last = 0, max(limit, 100), None
        while scanned < max_scan:
            entries = self._run(self._range, key, lo, hi, batch, rev)
            full = self._take(entries, tset, out, limit)
            if full is not None:
                return out, full
            scanned += len(entries)
            if len(entries) < batch:
                return out, None
            last = entries[-1][0]
            lo, hi = (lo, f"({last}") if rev else (f"({last}", hi)
        return out, last

    def read_after(self, key: str, last_id: str, count: int = 100) -> list[tuple[str, dict[str, bytes]]]:
        return self._run(self._read_after, key, last_id, count)

    def last_id(self, key: str) -> str:
        return self._run(self._last_id, key)

    # hot spots
    def add_hotspots(self, cam_id: str, cells: Iterable[Sequence[float]], cell_m: float | None = None) -> None:
        """Accumulate close calls: ``cells`` of road-grid indices ``(ix, iy)`` or ``(ix, iy, weight)``."""
        self._run(self._add_hotspots, cam_id, cells, cell_m)

    def hotspots(self, cam_id: str, top: int = 100) -> dict[str, Any]:
        return self._run(self._hotspots, cam_id, top)

    # worker presence (who is alive, for the fair share of cameras); Redis server time, so clock
    # skew between machines does not matter
    def _now_ms(self) -> int:
        sec, usec = self.client.time()
        return int(sec) * 1000 + int(usec) // 1000

    def heartbeat_worker(self, worker_id: str, ttl_ms: int) -> None:
        now = self._now_ms()
        pipe = self.client.pipeline(transaction=False)
        pipe.zadd(self.keys.workers, {worker_id: now + int(ttl_ms)})
        pipe.zremrangebyscore(self.keys.workers, "-inf", now)
        pipe.execute()

    def live_workers(self) -> list[str]:
        members = self.client.zrangebyscore(self.keys.workers, self._now_ms(), "+inf")
        return sorted(_s(m) for m in members)

    def remove_worker(self, worker_id: str) -> None:
        self.client.zrem(self.keys.workers, worker_id)

    # webhooks (the dispatcher is async; these serve tools and tests)
    def list_webhooks(self) -> list[WebhookConfig]:
        return self._run(self._list_webhooks)

    def deliveries(self, webhook_id: str, limit: int = 100) -> list[DeliveryRecord]:
        return self._run(self._deliveries, webhook_id, limit)


class AsyncStore(_Ops):
    """Async store (the API): ``AsyncStore(redis.asyncio.Redis.from_url(url))``."""

    async def _run(self, build: Callable[..., Parser[T]], *args: Any, transaction: bool = False) -> T:
        pipe = self.client.pipeline(transaction=transaction)
        parse = build(pipe, *args)
        return parse(await pipe.execute())

    async def ping(self) -> bool:
        return bool(await self.client.ping())

    async def put_camera(self, cam_id: str, cfg: CameraConfig) -> int:
        version = await self._run(self._put_camera, cam_id, cfg, transaction=True)
        await self._run(self._after_camera_change, cam_id, version, True)
        return version

    async def get_camera(self, cam_id: str) -> tuple[CameraConfig, int] | None:
        return await self._run(self._get_camera, cam_id)

    async def delete_camera(self, cam_id: str) -> bool:
        existed, version = await self._run(self._delete_camera, cam_id, transaction=True)
        await self._run(self._after_camera_change, cam_id, version, False)
        return existed

    async def camera_version(self, cam_id: str) -> int:
        return await self._run(self._camera_version, cam_id)

    async def list_cameras(self) -> list[tuple[str, CameraConfig, int]]:
        return await self._run(self._get_cameras, await self._run(self._camera_ids))

    async def publish_state(self, cam_id: str, state: FrameState) -> str:
        return await self._run(self._publish_state, cam_id, state)

    async def latest_state(self, cam_id: str) -> FrameState | None:
        return await self._run(self._latest_state, cam_id)

    async def latest_state_raw(self, cam_id: str) -> bytes | None:
        """The latest `FrameState` JSON as stored (served as is: no parse and re-serialise per request)."""
        return await self._run(self._latest_state_raw, cam_id)

    async def camera_exists(self, cam_id: str) -> bool:
        return await self._run(self._camera_exists, cam_id)

    async def get_danger_map(self, cam_id: str) -> dict[str, Any] | None:
        return await self._run(self._get_danger_map, cam_id)

    async def get_frame_jpeg(self, cam_id: str) -> bytes | None:
        return await self._run(self._get_frame_jpeg, cam_id)

    async def frame_seq(self, cam_id: str) -> int:
        return await self._run(self._frame_seq, cam_id)

    async def get_status(self, cam_id: str) -> CameraStatus | None:
        return await self._run(self._get_status, cam_id)

    async def metrics(self, cam_id: str) -> dict[str, float]:
        return await self._run(self._metrics, cam_id)

    async def lease_owner(self, cam_id: str) -> str | None:
        return await self._run(self._lease_owner, cam_id)

    async def publish_alert(self, cam_id: str, alert: Alert) -> str:
        found = await self.get_camera(cam_id)
        alert = self._fill_alert(cam_id, alert, found[0] if found else None)
        sid = await self._run(self._publish_alert_global, cam_id, alert)
        await self._run(self._publish_alert_camera, cam_id, alert, sid)
        return sid

    async def read_alerts(
        self,
        camera: str | None = None,
        types: Iterable[str] | None = None,
        since: str | float | None = None,
        before: str | None = None,
        limit: int = 100,
        max_scan: int = 20000,
    ) -> tuple[list[tuple[str, Alert]], str | None]:
        """See `Store.read_alerts`."""
        key = self.alert_key(camera)
        lo, hi, rev = self._page_bounds(since, before)
        tset = set(types) if types else None
        out: list[tuple[str, Alert]] = []
        scanned, batch, last = 0, max(limit, 100), None
        while scanned < max_scan:
            entries = await self._run(self._range, key, lo, hi, batch, rev)
            full = self._take(entries, tset, out, limit)
            if full is not None:
                return out, full
            scanned += len(entries)
            if len(entries) < batch:
                return out, None
            last = entries[-1][0]
            lo, hi = (lo, f"({last}") if rev else (f"({last}", hi)
        return out, last

    async def read_after(self, key: str, last_id: str, count: int = 100) -> list[tuple[str, dict[str, bytes]]]:
        return await self._run(self._read_after, key, last_id, count)

    async def xread(self, key: str, last_id: str, count: int, block_ms: int) -> list[tuple[str, dict[str, bytes]]]:
        """Blocking read of entries after ``last_id`` (one stream)."""
        raw = await self.client.xread({key: last_id}, count=count, block=block_ms)
        return _entries(raw[0][1]) if raw else []

    async def last_id(self, key: str) -> str:
        return await self._run(self._last_id, key)

    async def hotspots(self, cam_id: str, top: int = 100) -> dict[str, Any]:
        return await self._run(self._hotspots, cam_id, top)

    # webhooks
    async def put_webhook(self, wh: WebhookConfig) -> None:
        await self._run(self._put_webhook, wh)

    async def list_webhooks(self) -> list[WebhookConfig]:
        return await self._run(self._list_webhooks)

    async def get_webhook(self, webhook_id: str) -> WebhookConfig | None:
        return await self._run(self._get_webhook, webhook_id)

    async def delete_webhook(self, webhook_id: str) -> bool:
        return await self._run(self._delete_webhook, webhook_id)

    async def log_delivery(self, webhook_id: str, rec: DeliveryRecord) -> None:
        await self._run(self._log_delivery, webhook_id, rec)

    async def deliveries(self, webhook_id: str, limit: int = 100) -> list[DeliveryRecord]:
        return await self._run(self._deliveries, webhook_id, limit)

    async def schedule_retry(self, member: str, payload: Mapping[str, Any], due: float) -> None:
        await self._run(self._schedule_retry, member, payload, due, transaction=True)

    async def finish_retry(self, member: str) -> None:
        await self._run(self._finish_retry, member, transaction=True)

    async def claim_retries(self, now: float, lease_s: float, n: int = 50) -> list[tuple[str, dict[str, Any]]]:
        return await self._run(self._claim_retries, now, lease_s, n)

    async def retry_count(self) -> int:
        return await self._run(self._retry_count)

    async def incr_webhook_metric(self, name: str, n: int = 1) -> None:
        await self._run(self._incr_webhook_metric, name, n)

    async def webhook_metrics(self) -> dict[str, float]:
        return await self._run(self._webhook_metrics)

    async def ensure_alert_group(self, group: str) -> None:
        """Create the consumer group on the global alert stream (from its start) if missing."""
        try:
            await self.client.xgroup_create(self.keys.alerts, group, id="0", mkstream=True)
        except Exception as err:  # redis.ResponseError BUSYGROUP: it exists already
            if not _group_exists_error(err):
                raise

    async def read_group(
        self, group: str, consumer: str, count: int, block_ms: int | None, pending: bool = False
    ) -> list[tuple[str, dict[str, bytes]]]:
        """New entries for this consumer (``pending=True``: those it read earlier but did not ack)."""
        raw = await self.client.xreadgroup(
            group, consumer, {self.keys.alerts: "0" if pending else ">"}, count=count, block=block_ms
        )
        if not raw:
            return []
        return _entries(raw[0][1])  # an entry trimmed meanwhile has no fields: ack it and move on

    async def ack(self, group: str, ids: Sequence[str]) -> None:
        if ids:
            await self.client.xack(self.keys.alerts, group, *ids)

    async def autoclaim(self, group: str, consumer: str, min_idle_ms: int, count: int = 100) -> int:
        """Take over entries other (dead) consumers read but never acked; returns how many."""
        res = await self.client.xautoclaim(self.keys.alerts, group, consumer, min_idle_ms, "0-0", count=count)
        claimed = res[1] if isinstance(res, list | tuple) and len(res) > 1 else []
        return len(claimed)

    # API keys
    async def put_api_key(self, key: str, name: str, role: str) -> None:
        await self._run(self._put_api_key, key, name, role)

    async def lookup_api_key(self, key: str) -> dict[str, str] | None:
        return await self._run(self._lookup_api_key, key)

    async def list_api_keys(self) -> list[dict[str, str]]:
        return await self._run(self._list_api_keys)

    async def count_api_keys(self) -> int:
        return await self._run(self._count_api_keys)

    async def delete_api_key(self, name: str) -> bool:
        raw = await self.client.hgetall(self.keys.apikeys)
        for h, v in raw.items():
            if json.loads(v).get("name") == name:
                await self.client.hdel(self.keys.apikeys, h)
                return True
        return False
