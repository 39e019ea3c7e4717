"""Which cameras this worker serves: leases in Redis, renewed, shared fairly among live workers.

Every worker runs the same loop every ``ttl / 3``:

1. renew the leases it holds; a lease that cannot be renewed because another worker holds it
   is lost and its camera stopped at once.  One that vanished (Redis restarted without its
   data) is claimed again.  If Redis cannot be reached at all the worker keeps its cameras:
   nobody can take them over while Redis is down, and stopping would miss crashes; once Redis
   answers again the renewal decides;
2. announce itself (a presence key with the same TTL) and count the live workers;
3. claim free cameras up to its fair share ``ceil(cameras / live workers)`` (and ``max_cameras``),
   preferring the cameras it ranks highest by rendezvous hashing so that workers starting at
   the same moment do not race for the same ones; a camera nobody has claimed for a whole
   lease time is taken even beyond the share (so no camera is ever left orphaned);
4. give back cameras beyond its share when more workers have joined, so load spreads.

A dead worker's leases expire after the TTL and the others take its cameras on their next
loop: take-over within ``ttl * 4/3``.  The Redis keys themselves live in ``service/store.py``;
this module is only the decision logic over a small store interface.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import redis

log = logging.getLogger(__name__)

REDIS_ERRORS = (redis.ConnectionError, redis.TimeoutError, redis.BusyLoadingError, OSError)


class LeaseStore(Protocol):
    def camera_ids(self) -> list[str]: ...
    def claim_camera(self, cam_id: str, worker_id: str, ttl_ms: int) -> bool: ...
    def renew_lease(self, cam_id: str, worker_id: str, ttl_ms: int) -> bool: ...
    def release_lease(self, cam_id: str, worker_id: str) -> None: ...
    def lease_owner(self, cam_id: str) -> str | None: ...
    def heartbeat_worker(self, worker_id: str, ttl_ms: int) -> None: ...
    def live_workers(self) -> list[str]: ...


def rendezvous_rank(cam_id: str, worker_id: str) -> int:
    """Highest-random-weight score: each worker ranks cameras differently but every worker agrees on the scores."""
    return int.from_bytes(hashlib.blake2b(f"{cam_id}\x00{worker_id}".encode(), digest_size=8).digest(), "big")


def fair_share(n_cameras: int, n_workers: int, max_cameras: int | None = None) -> int:
    share = math.ceil(n_cameras / max(1, n_workers))
    return share if max_cameras is None else min(share, max_cameras)


@dataclass(frozen=True)
class LeasePlan:
    claim: list[str]
    release: list[str]


def plan_leases(
    cameras: list[str],
    owners: dict[str, str | None],
    me: str,
    n_workers: int,
    max_cameras: int | None = None,
    orphans: set[str] | frozenset[str] = frozenset(),
) -> LeasePlan:
    """What to claim and what to give back, given every camera's current lease owner.

    ``orphans`` are free cameras that nobody has claimed for a whole lease time: they are
    claimed even beyond the fair share (but never beyond ``max_cameras``).
    """
    mine = sorted((c for c in cameras if owners.get(c) == me), key=lambda c: rendezvous_rank(c, me), reverse=True)
    share = fair_share(len(cameras), n_workers, max_cameras)
    if len(mine) > share:
        return LeasePlan(claim=[], release=mine[share:])  # the ones this worker ranks lowest go first
    free = sorted((c for c in cameras if owners.get(c) is None), key=lambda c: rendezvous_rank(c, me), reverse=True)
    claim = free[: share - len(mine)]
    cap = max_cameras if max_cameras is not None else len(cameras)
    extra = [c for c in free if c in orphans and c not in claim]
    claim += extra[: max(0, cap - len(mine) - len(claim))]
    return LeasePlan(claim=claim, release=[])


@dataclass
class LeaseManager:
    """Runs the loop above; :meth:`tick` returns the cameras this worker should be serving now."""

    store: LeaseStore
    worker_id: str
    ttl_s: float
    max_cameras: int | None = None
    clock: Callable[[], float] = time.monotonic
    # Called with a camera id just before its lease is given back (rebalancing, deletion), so the
    # worker stops serving it first and two workers never publish for one camera at once.
    before_release: Callable[[str], None] | None = None
    owned: set[str] = field(default_factory=set)
    redis_ok: bool = True
    last_error: str | None = None
    _free_since: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.ttl_s > 0:
            raise ValueError(f"lease TTL must be > 0 s, got {self.ttl_s}")
        if self.max_cameras is not None and self.max_cameras < 0:
            raise ValueError(f"max_cameras must be >= 0 or None, got {self.max_cameras}")

    @property
    def ttl_ms(self) -> int:
        return max(1, round(self.ttl_s * 1000))

    @property
    def renew_interval_s(self) -> float:
        return self.ttl_s / 3.0

    def tick(self) -> set[str]:
        try:
            self._tick()
            self.redis_ok, self.last_error = True, None
        except REDIS_ERRORS as err:
            # Keep serving what we hold (see the module docstring); the next tick decides.
            if self.redis_ok:
                log.warning(
                    "worker %s: Redis unreachable (%s); keeping %d camera(s)", self.worker_id, err, len(self.owned)
                )
            self.redis_ok, self.last_error = False, f"Redis unreachable: {err}"
        return set(self.owned)

    def _tick(self) -> None:
        store, me, ttl = self.store, self.worker_id, self.ttl_ms
        for cam in sorted(self.owned):
            if store.renew_lease(cam, me, ttl):
                continue
            owner = store.lease_owner(cam)
            if owner is None and store.claim_camera(cam, me, ttl):
                log.info("worker %s: lease on %s had vanished; claimed it again", me, cam)
                continue
            log.warning("worker %s: lost the lease on %s (now %s); stopping it", me, cam, owner)
            self.owned.discard(cam)
        store.heartbeat_worker(me, ttl)
        workers = set(store.live_workers()) | {me}
        cameras = sorted(store.camera_ids())
        for cam in sorted(self.owned - set(cameras)):  # deleted while we served it
            self._before_release(cam)
            store.release_lease(cam, me)
            self.owned.discard(cam)
        owners = {cam: (me if cam in self.owned else store.lease_owner(cam)) for cam in cameras}
        now = self.clock()
        for cam in cameras:
            if owners[cam] is None:
                self._free_since.setdefault(cam, now)
            else:
                self._free_since.pop(cam, None)
        for cam in list(self._free_since):
            if cam not in owners:
                del self._free_since[cam]
        orphans = {c for c, t0 in self._free_since.items() if now - t0 >= self.ttl_s}
        plan = plan_leases(cameras, owners, me, len(workers), self.max_cameras, orphans)
        for cam in plan.release:
            log.info("worker %s: giving %s back so the %d workers share the cameras", me, cam, len(workers))
            self._before_release(cam)
            store.release_lease(cam, me)
            self.owned.discard(cam)
        for cam in plan.claim:
            if store.claim_camera(cam, me, ttl):
                log.info("worker %s: claimed %s", me, cam)
                self.owned.add(cam)
                self._free_since.pop(cam, None)

    def _before_release(self, cam: str) -> None:
        if self.before_release is not None:
            self.before_release(cam)

    def release_all(self) -> None:
        """Give every lease back (clean shutdown) so another worker takes the cameras at once."""
        for cam in sorted(self.owned):
            try:
                self.store.release_lease(cam, self.worker_id)
            except REDIS_ERRORS as err:
                log.warning(
                    "worker %s: could not release %s: %s (it expires in %.1f s)", self.worker_id, cam, err, self.ttl_s
                )
        self.owned.clear()
