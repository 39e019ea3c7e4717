"""Webhooks, the pure part: subscriber models, the signature scheme, back-off, and the address check.

Delivery itself (HTTP) lives in ``api/webhook_dispatcher.py``; this module knows nothing of HTTP.

Signature scheme (documented in the README, stable):

* headers ``X-Crashcast-Timestamp: <unix seconds, integer>`` and
  ``X-Crashcast-Signature: v1=<hex HMAC-SHA256(secret, "<timestamp>." + body)>``, where ``body``
  is the exact bytes of the request body (compact JSON of the alert);
* a receiver recomputes the HMAC over the timestamp it was sent and the raw body, compares it in
  constant time, and refuses timestamps older than a few minutes (replay protection);
* ``Idempotency-Key: <alert id>:<update>`` (plus ``X-Crashcast-Alert-Id``): delivery is at least
  once, so a receiver dedupes on this key.  An incident keeps its alert id across updates (the
  ``update`` counter grows), so the key names one alert message exactly.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import random
import secrets
import socket
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.camera_config import check_camera_id
from service.schemas import AlertType

SIGNATURE_HEADER = "X-Crashcast-Signature"
TIMESTAMP_HEADER = "X-Crashcast-Timestamp"
ALERT_ID_HEADER = "X-Crashcast-Alert-Id"
DELIVERY_HEADER = "X-Crashcast-Delivery"
IDEMPOTENCY_HEADER = "Idempotency-Key"
SIGNATURE_VERSION = "v1"


class WebhookURLError(ValueError):
    """A webhook URL that may not be called (bad form, unresolvable, or a private address)."""


# --------------------------------------------------------------------------- models


class WebhookIn(BaseModel):
    """``POST /api/v1/webhooks`` body: one subscriber."""

    model_config = ConfigDict(extra="forbid")

    url: str = Field(min_length=8, max_length=2000, description="http(s) URL the alerts are POSTed to")
    secret: str | None = Field(
        default=None, min_length=16, max_length=256, description="HMAC key (generated and returned once if omitted)"
    )
    types: list[AlertType] | None = Field(default=None, description="alert types to deliver (all when omitted)")
    cameras: list[str] | None = Field(default=None, description="camera ids to deliver (all when omitted)")
    description: str = Field(default="", max_length=500)

    @field_validator("url")
    @classmethod
    def _url_form(cls, v: str) -> str:
        parse_webhook_url(v)
        return v

    @field_validator("cameras")
    @classmethod
    def _cams(cls, v: list[str] | None) -> list[str] | None:
        if v is not None:
            for cam in v:
                check_camera_id(cam)
        return v


class WebhookConfig(WebhookIn):
    id: str
    secret: str = Field(min_length=16, max_length=256)
    created_at: float
    since_id: str = Field(default="0-0", description="alerts after this alert-stream id are delivered")

    def matches(self, alert_type: str, camera: str | None) -> bool:
        if self.types is not None and alert_type not in self.types:
            return False
        return self.cameras is None or camera in self.cameras

    def public(self) -> WebhookOut:
        return WebhookOut(**self.model_dump(exclude={"secret"}))


class WebhookOut(BaseModel):
    """A subscriber as the API shows it: the secret is never shown again."""

    id: str
    url: str
    types: list[AlertType] | None
    cameras: list[str] | None
    description: str
    created_at: float
    since_id: str


def new_webhook(spec: WebhookIn, since_id: str, now: float | None = None) -> WebhookConfig:
    data = spec.model_dump()
    data["secret"] = spec.secret or secrets.token_urlsafe(32)
    return WebhookConfig(
        **data, id=uuid.uuid4().hex[:16], created_at=time.time() if now is None else now, since_id=since_id
    )


DeliveryOutcome = Literal["delivered", "retrying", "gave_up", "refused"]


class DeliveryRecord(BaseModel):
    """One delivery attempt, as logged in Redis and shown by ``GET /webhooks/{id}/deliveries``."""

    model_config = ConfigDict(extra="forbid")

    stream_id: str
    alert_id: str
    update: int = 0
    attempt: int
    at: float
    outcome: DeliveryOutcome
    http_status: int | None = None
    error: str | None = None
    duration_ms: float | None = None
    next_attempt_at: float | None = None


# --------------------------------------------------------------------------- signing


def sign(secret: str, timestamp: int | str, body: bytes) -> str:
    """``v1=<hex>``: HMAC-SHA256 keyed with ``secret`` over ``b"<timestamp>." + body``."""
    mac = hmac.new(secret.encode(), str(timestamp).encode() + b"." + body, hashlib.sha256)
    return f"{SIGNATURE_VERSION}={mac.hexdigest()}"


def signature_headers(secret: str, body: bytes, alert_id: str, update: int, now: float | None = None) -> dict[str, str]:
    ts = int(time.time() if now is None else now)
    return {
        "Content-Type": "application/json",
        TIMESTAMP_HEADER: str(ts),
        SIGNATURE_HEADER: sign(secret, ts, body),
        ALERT_ID_HEADER: alert_id,
        IDEMPOTENCY_HEADER: f"{alert_id}:{update}",
    }


def verify_signature(
    secret: str,
    body: bytes,
    timestamp: str | None,
    signature: str | None,
    tolerance_s: float = 300.0,
    now: float | None = None,
) -> bool:
    """True when ``signature`` is ours for this body and timestamp, and the timestamp is fresh."""
    if not timestamp or not signature:
        return False
    try:
        ts = int(timestamp)
    except ValueError:
        return False
    if abs((time.time() if now is None else now) - ts) > tolerance_s:
        return False
    # Several comma-separated signatures are allowed (secret rotation); any match will do.
    expected = sign(secret, ts, body)
    return any(hmac.compare_digest(expected, s.strip()) for s in signature.split(","))


def backoff_delay(attempt: int, base_s: float, cap_s: float, rng: random.Random | None = None) -> float:
    """Delay before retry ``attempt`` (1 = the first retry): exponential, capped, "equal jitter".

    Half the delay is fixed so retries never bunch at zero, half random so many failing
    subscribers do not retry in lockstep.
    """
    d = min(cap_s, base_s * math.pow(2.0, max(0, attempt - 1)))
    r = (rng or random).random()
    return d * (0.5 + 0.5 * r)


# --------------------------------------------------------------------------- address check


@dataclass(frozen=True)
class Allowlist:
    """Private or loopback destinations explicitly allowed (``CRASHCAST_WEBHOOK_ALLOWLIST``)."""

    networks: tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...] = ()
    hosts: frozenset[str] = field(default_factory=frozenset)

    def allows(self, host: str, addr: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
        return host.lower() in self.hosts or any(addr in net for net in self.networks)


def parse_allowlist(text: str) -> Allowlist:
    """``"127.0.0.1,10.0.0.0/8,hooks.internal"`` -> networks and host names."""
    nets: list[ipaddress.IPv4Network | ipaddress.IPv6Network] = []
    hosts: set[str] = set()
    for raw in text.split(","):
        item = raw.strip()
        if not item:
            continue
        try:
            nets.append(ipaddress.ip_network(item, strict=False))
        except ValueError:
            hosts.add(item.lower())
    return Allowlist(tuple(nets), frozenset(hosts))


def parse_webhook_url(url: str) -> tuple[str, int]:
    """Check the URL's form; return (host, port)."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as err:
        raise WebhookURLError(f"invalid webhook URL {url!r}: {err}") from None
    if parts.scheme not in ("http", "https"):
        raise WebhookURLError(f"webhook URL must start with http:// or https://, got {url!r}")
    if not parts.hostname:
        raise WebhookURLError(f"webhook URL has no host: {url!r}")
    if parts.username or parts.password:
        raise WebhookURLError("webhook URL must not carry credentials; use the signing secret instead")
    return parts.hostname, port or (443 if parts.scheme == "https" else 80)


def check_addresses(host: str, addresses: Iterable[str], allowlist: Allowlist) -> None:
    """Refuse when any address the host resolves to is not public and not allow-listed.

    Every address must pass: a host name resolving to one public and one private address
    could otherwise be steered to the private one.
    """
    addrs = list(addresses)
    if not addrs:
        raise WebhookURLError(f"webhook host {host!r} does not resolve to any address")
    for a in addrs:
        ip = ipaddress.ip_address(a.split("%", 1)[0])
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        if ip.is_multicast or ip.is_unspecified:
            raise WebhookURLError(f"webhook host {host!r} resolves to {ip}, which is not a unicast address")
        if not ip.is_global and not allowlist.allows(host, ip):
            raise WebhookURLError(
                f"webhook host {host!r} resolves to {ip}, a private, loopback or reserved address; "
                "refused unless CRASHCAST_WEBHOOK_ALLOWLIST names it"
            )


def resolve(host: str, port: int) -> list[str]:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as err:
        raise WebhookURLError(f"cannot resolve webhook host {host!r}: {err}") from None
    return sorted({str(info[4][0]) for info in infos})


def check_webhook_url(url: str, allowlist: Allowlist, resolver: Callable[[str, int], list[str]] = resolve) -> None:
    """Full check of a webhook URL (form, resolution, address ranges); raises `WebhookURLError`."""
    host, port = parse_webhook_url(url)
    try:
        addrs = [str(ipaddress.ip_address(host))]
    except ValueError:
        addrs = resolver(host, port)
    check_addresses(host, addrs, allowlist)
