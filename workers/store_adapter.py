"""The worker's view of ``service.store.Store``: camera ids for the lease loop, and worker presence.

``Store`` owns every key.  One thing the lease loop needs is not in it yet, so it lives here
until they move there: worker presence (who is alive, to compute the fair share of cameras), kept as a
sorted set ``P:workers`` of worker id -> expiry (Redis server time, ms, so clock skew between
machines does not matter).  TODO(store): move ``heartbeat_worker`` / ``live_workers`` /
``remove_worker`` into ``service/store.py``.
"""

from __future__ import annotations

from typing import Any

from service.store import Store


class WorkerStore:
    """Delegates everything to a `Store`; adds worker presence."""

    def __init__(self, store: Store) -> None:
        self._store = store

    def __getattr__(self, name: str) -> Any:
        return getattr(self._store, name)

    @property
    def _presence_key(self) -> str:
        return f"{self._store.keys.p}:workers"

    def _now_ms(self) -> int:
        sec, usec = self._store.client.time()
        return int(sec) * 1000 + int(usec) // 1000

    def heartbeat_worker(self, worker_id: str, ttl_ms: int) -> None:
        now = self._now_ms()
        pipe = self._store.client.pipeline(transaction=False)
        pipe.zadd(self._presence_key, {worker_id: now + int(ttl_ms)})
        pipe.zremrangebyscore(self._presence_key, "-inf", now)
        pipe.execute()

    def live_workers(self) -> list[str]:
        now = self._now_ms()
        members = self._store.client.zrangebyscore(self._presence_key, now, "+inf")
        return sorted(m.decode() if isinstance(m, bytes) else str(m) for m in members)

    def remove_worker(self, worker_id: str) -> None:
        self._store.client.zrem(self._presence_key, worker_id)


def make_store(client: Any, settings: Any) -> WorkerStore:
    """A `WorkerStore` over ``Store.from_settings(client, settings)`` (stream bounds, TTLs, prefix)."""
    return WorkerStore(Store.from_settings(client, settings))
