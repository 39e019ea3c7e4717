"""Webhook subscribers and API keys (admin)."""

from __future__ import annotations

import asyncio
import secrets

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from pydantic import BaseModel, Field

from api.auth import Role, require
from service.webhooks import (
    DeliveryRecord,
    WebhookIn,
    WebhookOut,
    WebhookURLError,
    check_webhook_url,
    new_webhook,
    parse_allowlist,
)

router = APIRouter(tags=["webhooks"], dependencies=[Depends(require("admin"))])


class WebhookCreated(WebhookOut):
    secret: str = Field(description="the HMAC-SHA256 signing secret; shown only in this response")


class WebhookList(BaseModel):
    webhooks: list[WebhookOut]


class DeliveryList(BaseModel):
    webhook: str
    deliveries: list[DeliveryRecord]


@router.post(
    "/webhooks",
    response_model=WebhookCreated,
    status_code=201,
    summary="Register a webhook (URL, secret, alert types, cameras)",
    description="Deliveries are signed: `X-Crashcast-Signature: v1=hex(HMAC-SHA256(secret, timestamp + '.' + body))` "
    "with `X-Crashcast-Timestamp`; `Idempotency-Key: <alert id>:<update>`. URLs resolving to private, loopback "
    "or reserved addresses are refused (422) unless CRASHCAST_WEBHOOK_ALLOWLIST names them.",
)
async def create_webhook(spec: WebhookIn, request: Request) -> WebhookCreated:
    settings = request.app.state.settings
    try:
        # getaddrinfo may block on DNS: keep it off the event loop.
        await asyncio.to_thread(check_webhook_url, spec.url, parse_allowlist(settings.webhook_allowlist))
    except WebhookURLError as err:
        raise HTTPException(422, str(err)) from None
    store = request.app.state.store
    wh = new_webhook(spec, since_id=await store.last_id(store.keys.alerts))
    await store.put_webhook(wh)
    return WebhookCreated(**wh.public().model_dump(), secret=wh.secret)


@router.get("/webhooks", response_model=WebhookList, summary="List webhooks (secrets are not shown)")
async def list_webhooks(request: Request) -> WebhookList:
    return WebhookList(webhooks=[w.public() for w in await request.app.state.store.list_webhooks()])


@router.get("/webhooks/{webhook_id}", response_model=WebhookOut, summary="Read a webhook")
async def get_webhook(webhook_id: str, request: Request) -> WebhookOut:
    wh = await request.app.state.store.get_webhook(webhook_id)
    if wh is None:
        raise HTTPException(404, f"unknown webhook {webhook_id!r}")
    return wh.public()


@router.delete("/webhooks/{webhook_id}", status_code=204, summary="Delete a webhook")
async def delete_webhook(webhook_id: str, request: Request) -> Response:
    if not await request.app.state.store.delete_webhook(webhook_id):
        raise HTTPException(404, f"unknown webhook {webhook_id!r}")
    return Response(status_code=204)


@router.get(
    "/webhooks/{webhook_id}/deliveries",
    response_model=DeliveryList,
    summary="Delivery history, newest first (every attempt, its outcome and HTTP status)",
)
async def deliveries(webhook_id: str, request: Request, limit: int = Query(100, ge=1, le=1000)) -> DeliveryList:
    store = request.app.state.store
    if await store.get_webhook(webhook_id) is None:
        raise HTTPException(404, f"unknown webhook {webhook_id!r}")
    return DeliveryList(webhook=webhook_id, deliveries=await store.deliveries(webhook_id, limit))


class KeyIn(BaseModel):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\-]+$")
    role: Role


class KeyOut(BaseModel):
    name: str
    role: Role


class KeyCreated(KeyOut):
    key: str = Field(description="the API key; shown only in this response")


keys_router = APIRouter(tags=["keys"], dependencies=[Depends(require("admin"))])


@keys_router.post("/keys", response_model=KeyCreated, status_code=201, summary="Create an API key (stored hashed)")
async def create_key(spec: KeyIn, request: Request) -> KeyCreated:
    store = request.app.state.store
    if any(k["name"] == spec.name for k in await store.list_api_keys()):
        raise HTTPException(409, f"an API key named {spec.name!r} exists; delete it first")
    key = secrets.token_urlsafe(32)
    await store.put_api_key(key, spec.name, spec.role)
    request.app.state.auth.invalidate()
    return KeyCreated(name=spec.name, role=spec.role, key=key)


@keys_router.get("/keys", response_model=list[KeyOut], summary="API keys created through the API (not the values)")
async def list_keys(request: Request) -> list[KeyOut]:
    return [KeyOut(name=k["name"], role=k["role"]) for k in await request.app.state.store.list_api_keys()]


@keys_router.delete("/keys/{name}", status_code=204, summary="Revoke an API key")
async def delete_key(name: str, request: Request) -> Response:
    if not await request.app.state.store.delete_api_key(name):
        raise HTTPException(404, f"unknown API key {name!r}")
    request.app.state.auth.invalidate()
    return Response(status_code=204)
