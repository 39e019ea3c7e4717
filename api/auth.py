"""API keys with roles: viewer < operator < admin.

* viewer reads everything (cameras, live state, alerts, metrics, WebSockets);
* operator also changes cameras and calibrations;
* admin also manages webhooks and API keys.

Keys come from ``CRASHCAST_API_KEYS="viewer:K1,operator:K2,admin:K3"`` (any number, comma
separated) and from keys an admin creates through ``POST /api/v1/keys`` (stored hashed in Redis).
REST takes ``Authorization: Bearer KEY``; WebSockets take the same header or ``?token=KEY``.

With no key configured at all the API is open (every caller is admin) -- the single-machine
``crashcast up`` / ``demo`` default.  It says so in the log at start-up; set keys for anything else.
"""

from __future__ import annotations

import hmac
import logging
import time
from dataclasses import dataclass
from typing import Literal

from fastapi import HTTPException, Request, WebSocket

from service.store import AsyncStore

Role = Literal["viewer", "operator", "admin"]
ROLES: dict[str, int] = {"viewer": 0, "operator": 1, "admin": 2}
log = logging.getLogger("crashcast.api")


class ApiKeyConfigError(ValueError):
    """``CRASHCAST_API_KEYS`` is malformed."""


def parse_api_keys(spec: str) -> list[tuple[str, str]]:
    """``"viewer:K1,operator:K2"`` -> [(role, key), ...]; refuses unknown roles and short keys."""
    out: list[tuple[str, str]] = []
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            continue
        role, sep, key = item.partition(":")
        role = role.strip().lower()
        if not sep or role not in ROLES:
            raise ApiKeyConfigError(
                f"CRASHCAST_API_KEYS entry {item.split(':')[0]!r}...: expected 'ROLE:KEY' with ROLE one of "
                f"{', '.join(ROLES)}, e.g. 'viewer:K1,operator:K2,admin:K3'"
            )
        if len(key.strip()) < 8:
            raise ApiKeyConfigError(f"CRASHCAST_API_KEYS: the {role} key is shorter than 8 characters")
        out.append((role, key.strip()))
    return out


@dataclass
class Principal:
    role: str
    name: str

    def allows(self, need: str) -> bool:
        return ROLES[self.role] >= ROLES[need]


OPEN = Principal("admin", "anonymous (open mode: no API keys configured)")


class Auth:
    def __init__(self, spec: str, store: AsyncStore) -> None:
        self.env_keys = parse_api_keys(spec)
        self.store = store
        self._open_cache: tuple[float, bool] = (0.0, False)

    async def is_open(self) -> bool:
        if self.env_keys:
            return False
        # Cache the (cheap) count briefly: it is asked on every request.
        at, value = self._open_cache
        if time.monotonic() - at < 1.0:
            return value
        value = await self.store.count_api_keys() == 0
        self._open_cache = (time.monotonic(), value)
        return value

    def invalidate(self) -> None:
        self._open_cache = (0.0, False)

    async def principal(self, token: str | None) -> Principal | None:
        if await self.is_open():
            return OPEN
        if not token:
            return None
        best: Principal | None = None
        for role, key in self.env_keys:
            # Compare every key (constant time each) so timing says nothing about which matched.
            if hmac.compare_digest(token.encode(), key.encode()) and (best is None or ROLES[role] > ROLES[best.role]):
                best = Principal(role, f"env:{role}")
        if best is not None:
            return best
        found = await self.store.lookup_api_key(token)
        return None if found is None else Principal(found["role"], found["name"])


def bearer(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value.strip() else None


def require(need: Role):
    """FastAPI dependency: 401 without a valid key, 403 when its role is below ``need``."""

    async def dep(request: Request) -> Principal:
        auth: Auth = request.app.state.auth
        token = bearer(request.headers.get("authorization"))
        p = await auth.principal(token)
        if p is None:
            detail = "missing API key: send 'Authorization: Bearer KEY'" if token is None else "invalid API key"
            raise HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})
        if not p.allows(need):
            raise HTTPException(403, f"this needs the {need} role; the key given has the {p.role} role")
        return p

    dep.__name__ = f"require_{need}"
    return dep


async def ws_principal(ws: WebSocket, need: Role) -> tuple[Principal | None, int, str]:
    """(principal, http status, reason) for a WebSocket handshake: header first, then ``?token=``."""
    auth: Auth = ws.app.state.auth
    token = bearer(ws.headers.get("authorization")) or ws.query_params.get("token")
    p = await auth.principal(token)
    if p is None:
        return (
            None,
            401,
            "missing API key (Authorization: Bearer KEY or ?token=KEY)" if not token else "invalid API key",
        )
    if not p.allows(need):
        return None, 403, f"this needs the {need} role; the key given has the {p.role} role"
    return p, 200, ""
