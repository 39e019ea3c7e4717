"""The Redis layer against a real Redis server: keys, payloads, streams, leases, embedded server."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import redis
from _svc import wait_until
from pydantic import ValidationError

from service.calibration import Calibration
from service.camera_config import CameraConfig, CameraStatus, check_camera_id
from service.redis_server import EmbeddedRedis
from service.schemas import Alert, FrameState, VehicleState
from service.store import Keys, Store, since_to_id

VP = {"vp1": [700.0, -200.0], "vp2": [-3000.0, 400.0], "pp": [640.0, 360.0], "scale": 0.05}


def camera(name: str = "Gate 4", **kw: object) -> CameraConfig:
    data: dict = {
        "source": "rtsp://127.0.0.1/cam",
        "name": name,
        "location": {"lat": 49.19, "lon": 16.61, "road": "D1 km 190", "direction": "Praha"},
        "calibration": VP,
        "roi": [[0, 300], [1280, 300], [1280, 720], [0, 720]],
        "speed_limit_kmh": 130,
    }
    data.update(kw)
    return CameraConfig.model_validate(data)


def alert(i: int, kind: str = "conflict", **kw: object) -> Alert:
    return Alert(
        id=f"inc-{i}", type=kind, frame=i, t=i / 25, vehicles=[i, i + 1], location_m=(i, 1.5), severity=0.5, **kw
    )


def vehicle(vid: int, x: float) -> VehicleState:
    fp = [(x, 0.0), (x + 4.5, 0.0), (x + 4.5, 1.8), (x, 1.8)]
    return VehicleState(id=vid, cls="car", x_m=x + 2.25, y_m=0.9, speed_kmh=50, footprint_m=fp, image_box=(0, 0, 1, 1))


# ---------------------------------------------------------------- camera configs


def test_camera_crud_and_versions(store: Store) -> None:
    assert store.get_camera("gate-4") is None and store.camera_version("gate-4") == 0
    v1 = store.put_camera("gate-4", camera())
    v2 = store.put_camera("gate-4", camera(name="Gate 4 north"))
    assert (v1, v2) == (1, 2)
    cfg, version = store.get_camera("gate-4")
    assert cfg.name == "Gate 4 north" and version == 2 == store.camera_version("gate-4")
    store.put_camera("a.b_c", camera(name="other"))
    assert [c for c, _, _ in store.list_cameras()] == ["a.b_c", "gate-4"]
    assert store.delete_camera("gate-4") is True
    assert store.get_camera("gate-4") is None
    # The version survives the deletion (and grows), so a polling worker notices it.
    assert store.camera_version("gate-4") == 3
    assert [c for c, _, _ in store.list_cameras()] == ["a.b_c"]
    assert store.delete_camera("gate-4") is False
    # Keys carry the camera's hash tag (Redis Cluster shards by it).
    assert set(store.client.keys("*gate-4*")) == {b"cc:{cam:gate-4}:version"}


def test_camera_change_is_published(store: Store) -> None:
    ps = store.subscribe_changes()
    wait_until(lambda: store.client.pubsub_numsub(store.keys.changes)[0][1] == 1, 5, "subscription")
    v = store.put_camera("c1", camera())
    msg = wait_until(lambda: ps.get_message(timeout=0.1), 5, "change message")
    assert msg["data"] == f"c1:{v}".encode()
    ps.close()


def test_calibration_is_stored_resolved_and_validated() -> None:
    cfg = camera()
    expected = Calibration(np.array(VP["vp1"]), np.array(VP["vp2"]), np.array(VP["pp"]), VP["scale"])
    assert cfg.calibration["focal"] == pytest.approx(expected.focal)
    assert cfg.calibration_obj().focal == pytest.approx(expected.focal)
    # (vp1 - pp)·(vp2 - pp) > 0: no real camera; the reason is in the error.
    with pytest.raises(ValidationError, match=r"impossible calibration.*>= 0"):
        camera(calibration={"vp1": [700, -200], "vp2": [3000, 400], "pp": [640, 360]})
    with pytest.raises(ValidationError, match="roi"):
        camera(roi=[[0, 0], [10, 10], [20, 20]])  # zero area
    with pytest.raises(ValidationError, match="ttc_sec"):
        camera(thresholds={"ttc_sec": 1.0})  # a typo is refused, not ignored
    assert camera(thresholds={"ttc_s": 1.2}).thresholds == {"ttc_s": 1.2}
    with pytest.raises(ValueError, match="invalid camera id"):
        check_camera_id("cam}{x")


# ---------------------------------------------------------------- live state


def test_states_stream_latest_and_ttl(redis_url: str) -> None:
    client = redis.Redis.from_url(redis_url)
    store = Store(client, state_maxlen=50, latest_ttl_s=5.0)
    ids = [store.publish_state("c1", FrameState(frame=i, t=i / 25, vehicles=[vehicle(1, i)])) for i in range(1000)]
    assert ids == sorted(ids, key=lambda s: tuple(map(int, s.split("-"))))
    latest = store.latest_state("c1")
    assert latest.frame == 999 and latest.vehicles[0].x_m == pytest.approx(999 + 2.25)
    # Approximate trimming removes whole stream nodes (<= 100 entries each): bounded, never unbounded.
    n = client.xlen(store.keys.cam("c1", "states"))
    assert 50 <= n <= 50 + 100
    ttl = client.pttl(store.keys.cam("c1", "latest"))
    assert 0 < ttl <= 5000
    # Stored exactly as states.jsonl writes it (alias "class", compact JSON).
    raw = json.loads(client.get(store.keys.cam("c1", "latest")))
    assert raw["vehicles"][0]["class"] == "car"


def test_frame_danger_status_hotspots_metrics(redis_url: str) -> None:
    store = Store(redis.Redis.from_url(redis_url), status_stale_s=0.5)
    assert store.get_frame_jpeg("c1") is None
    assert store.put_frame_jpeg("c1", b"\xff\xd8one") == 1
    assert store.put_frame_jpeg("c1", b"\xff\xd8two") == 2
    assert store.get_frame_jpeg("c1") == b"\xff\xd8two"
    grid = {"origin_m": [0.0, -2.0], "cell_m": 0.25, "danger": np.array([[0.0, 0.5], [np.nan, 1.0]])}
    store.put_danger_map("c1", grid)
    assert store.get_danger_map("c1") == {"origin_m": [0.0, -2.0], "cell_m": 0.25, "danger": [[0.0, 0.5], [None, 1.0]]}
    store.put_status("c1", CameraStatus(online=True, fps=25.0, dropped_frames=3, last_frame_at=time.time()))
    st = store.get_status("c1")
    assert st.online and st.fps == 25.0 and st.dropped_frames == 3
    time.sleep(0.6)  # no report for longer than status_stale_s: offline, whatever the worker said
    assert store.get_status("c1").online is False
    store.add_hotspots("c1", [(3, 4), (3, 4, 2.5), (-1, 0)], cell_m=2.0)
    hs = store.hotspots("c1")
    assert hs["cell_m"] == 2.0
    assert hs["cells"][0] == {"ix": 3, "iy": 4, "score": 3.5, "x_m": 7.0, "y_m": 9.0}
    assert hs["cells"][1]["ix"] == -1 and hs["cells"][1]["score"] == 1.0
    store.record_frame("c1", dropped=2, stage_seconds={"detect": 0.02, "track": 3.0})
    store.record_frame("c1", stage_seconds={"detect": 0.004})
    m = store.metrics("c1")
    assert m["frames_total"] == 2 and m["frames_dropped_total"] == 2
    assert m["stage_seconds_count:detect"] == 2 and m["stage_seconds_sum:detect"] == pytest.approx(0.024)
    assert m["stage_seconds_bucket:detect:0.025"] == 1 and m["stage_seconds_bucket:detect:0.005"] == 1
    assert m["stage_seconds_bucket:track:+Inf"] == 1


# ---------------------------------------------------------------- alerts


def test_alerts_carry_camera_and_share_ids(store: Store) -> None:
    store.put_camera("gate-4", camera())
    sid = store.publish_alert("gate-4", alert(1))
    [(gid, g)], nxt = store.read_alerts()
    [(cid, c)], _ = store.read_alerts(camera="gate-4")
    assert nxt is None
    assert gid == cid == sid
    for a in (g, c):
        assert a.camera == "gate-4" and a.camera_name == "Gate 4"
        assert a.camera_location == {"lat": 49.19, "lon": 16.61, "road": "D1 km 190", "direction": "Praha"}
    assert store.metrics("gate-4")["alerts_total:conflict"] == 1


def test_alert_paging_and_filters(store: Store) -> None:
    kinds = ["conflict", "speeding", "crash_detected"]
    sids = []
    for i in range(25):
        sids.append(store.publish_alert("c1" if i % 2 == 0 else "c2", alert(i, kinds[i % 3])))
    # Newest first, continued with before=<next>: every alert once, in order.
    seen, cursor = [], None
    while True:
        page, cursor = store.read_alerts(before=cursor, limit=10)
        seen += [s for s, _ in page]
        if cursor is None:
            break
    assert seen == sids[::-1]
    # Oldest first from since=0, continued with since=<next>.
    seen, cursor = [], "0"
    while cursor is not None:
        page, cursor = store.read_alerts(since=cursor, limit=7)
        seen += [s for s, _ in page]
    assert seen == sids
    # Filters: type and camera.
    crash = [s for s, a in store.read_alerts(types=["crash_detected"], since="0", limit=100)[0]]
    assert crash == [sids[i] for i in range(25) if i % 3 == 2]
    c2 = [a.frame for _, a in store.read_alerts(camera="c2", since="0", limit=100)[0]]
    assert c2 == [i for i in range(25) if i % 2 == 1]
    # since as unix seconds: stored at or after that time.
    t_split = int(sids[10].split("-")[0]) / 1000.0
    later = [s for s, _ in store.read_alerts(since=t_split, limit=100)[0]]
    assert later[0] == next(s for s in sids if int(s.split("-")[0]) >= int(t_split * 1000))
    assert later == [s for s in sids if int(s.split("-")[0]) >= int(t_split * 1000)]
    with pytest.raises(ValueError, match="invalid 'since'"):
        since_to_id("yesterday")


# ---------------------------------------------------------------- leases


def test_leases_claim_renew_release_expire(store: Store) -> None:
    assert store.claim_camera("c1", "w1", 300)
    assert not store.claim_camera("c1", "w2", 300)
    assert store.claim_camera("c1", "w1", 300)  # re-claim by the owner renews
    assert not store.renew_lease("c1", "w2", 300)
    assert store.renew_lease("c1", "w1", 300)
    assert not store.release_lease("c1", "w2") and store.lease_owner("c1") == "w1"
    assert store.release_lease("c1", "w1") and store.lease_owner("c1") is None
    assert store.claim_camera("c1", "w1", 150)
    time.sleep(0.3)  # w1 died: its lease runs out and another worker takes over
    assert store.lease_owner("c1") is None
    assert store.claim_camera("c1", "w2", 1000) and not store.renew_lease("c1", "w1", 1000)
    store.heartbeat_worker("w2", 1000)
    store.heartbeat_worker("w3", 1)
    time.sleep(0.01)
    assert store.live_workers() == ["w2"]


def test_keys_refuse_bad_prefix() -> None:
    with pytest.raises(ValueError, match="prefix"):
        Keys("a{b}")


# ---------------------------------------------------------------- embedded server


def test_embedded_redis_persists_across_restart(tmp_path: Path) -> None:
    data = tmp_path / "data"
    with EmbeddedRedis(data) as srv:
        store = Store(redis.Redis.from_url(srv.url))
        store.put_camera("c1", camera())
        sid = store.publish_alert("c1", alert(7))
        # A second process given the same folder joins this server instead of starting another.
        other = EmbeddedRedis(data)
        assert other.start() == srv.url and not other.owned
        other.stop()  # not the owner: the server keeps running
        assert store.ping()
        store.client.close()
    assert not (data / "redis.json").exists()
    with pytest.raises(redis.ConnectionError):
        redis.Redis.from_url(srv.url, socket_connect_timeout=0.5).ping()
    with EmbeddedRedis(data, unix_socket=True) as srv2:  # same data, now on a unix socket
        assert srv2.url.startswith("unix://")
        store = Store(redis.Redis.from_url(srv2.url))
        assert store.get_camera("c1")[0].name == "Gate 4"
        assert [s for s, _ in store.read_alerts()[0]] == [sid]
        store.client.close()
