"""Alerts over REST, with filters and cursor paging."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from pydantic import BaseModel, Field

from api.auth import require
from api.common import CAM_ID_PATTERN, exists_or_404, store_of
from service.schemas import ALERT_TYPES, Alert

router = APIRouter(tags=["alerts"], dependencies=[Depends(require("viewer"))])


class AlertEntry(BaseModel):
    stream_id: str = Field(description="position in the alert stream; resume WebSockets with last_id=<stream_id>")
    alert: Alert


class AlertPage(BaseModel):
    alerts: list[AlertEntry]
    order: Literal["asc", "desc"]
    next: str | None = Field(
        description="cursor of the next page: pass it as `since` (ascending pages) or `before` (descending); "
        "null when there is no more"
    )


def parse_types(raw: list[str] | None) -> list[str] | None:
    if not raw:
        return None
    types = [t.strip() for item in raw for t in item.split(",") if t.strip()]
    bad = sorted(set(types) - set(ALERT_TYPES))
    if bad:
        raise HTTPException(422, f"unknown alert type(s) {bad}; expected some of {list(ALERT_TYPES)}")
    return types or None


@router.get(
    "/alerts",
    response_model=AlertPage,
    summary="Alerts, filtered by camera and type, paged",
    description="With `since` (a stream id, exclusive, or unix seconds) pages run oldest first and continue with "
    "`since=<next>`; without it, newest first, continuing with `before=<next>`.",
)
async def list_alerts(
    request: Request,
    camera: str | None = Query(None, pattern=CAM_ID_PATTERN, description="one camera id (all cameras if omitted)"),
    type: list[str] | None = Query(None, description="alert type(s), repeated or comma separated"),  # noqa: A002
    since: str | None = Query(None, description="stream id (exclusive) or unix seconds"),
    before: str | None = Query(None, description="stream id (exclusive): the page before it, newest first"),
    limit: int = Query(100, ge=1, le=1000),
) -> AlertPage:
    store = store_of(request)
    types = parse_types(type)
    if camera is not None:
        await exists_or_404(store, camera)
    if since is not None and before is not None:
        raise HTTPException(422, "give 'since' or 'before', not both")
    try:
        items, nxt = await store.read_alerts(camera=camera, types=types, since=since, before=before, limit=limit)
    except ValueError as err:
        raise HTTPException(422, str(err)) from None
    return AlertPage(
        alerts=[AlertEntry(stream_id=sid, alert=a) for sid, a in items], order="asc" if since else "desc", next=nxt
    )
