"""Live state of a camera: vehicles, gaps, danger map (JSON/PNG), hot spots, frame JPEG and MJPEG."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from api.auth import require
from api.common import CamId, exists_or_404, store_of
from api.render import danger_png
from service.gaps import pairwise_gaps
from service.schemas import FrameState

router = APIRouter(tags=["live"], dependencies=[Depends(require("viewer"))])


async def _latest(request: Request, cam_id: str) -> FrameState:
    store = store_of(request)
    await exists_or_404(store, cam_id)
    state = await store.latest_state(cam_id)
    if state is None:
        raise HTTPException(404, f"no live state for camera {cam_id!r} (no worker has published a frame recently)")
    return state


@router.get(
    "/cameras/{cam_id}/vehicles",
    response_model=FrameState,
    summary="The latest frame's vehicles: positions (m), speeds (km/h), footprints, predictions",
    description="Same fields as a line of states.jsonl.",
)
async def vehicles(cam_id: CamId, request: Request) -> Response:
    store = store_of(request)
    await exists_or_404(store, cam_id)
    raw = await store.latest_state_raw(cam_id)
    if raw is None:
        raise HTTPException(404, f"no live state for camera {cam_id!r} (no worker has published a frame recently)")
    return Response(raw, media_type="application/json", headers={"Cache-Control": "no-store"})


class GapPair(BaseModel):
    a: int
    b: int
    gap_m: float = Field(description="minimum distance between the two footprints (0 when they overlap)")


class Nearest(BaseModel):
    id: int
    neighbour: int | None
    gap_m: float | None


class GapsOut(BaseModel):
    camera: str
    frame: int
    t: float
    pairs: list[GapPair]
    nearest: list[Nearest]


@router.get(
    "/cameras/{cam_id}/gaps", response_model=GapsOut, summary="Gaps between neighbouring vehicles in the latest frame"
)
async def gaps(
    cam_id: CamId, request: Request, max_m: float = Query(50.0, gt=0, description="only pairs closer than this")
) -> GapsOut:
    state = await _latest(request, cam_id)
    ids = [v.id for v in state.vehicles]
    pairs: list[GapPair] = []
    nearest: list[Nearest] = [Nearest(id=i, neighbour=None, gap_m=None) for i in ids]
    if len(ids) >= 2:
        fp = np.asarray([v.footprint_m for v in state.vehicles], dtype=np.float64)
        g = pairwise_gaps(fp)
        iu, ju = np.triu_indices(len(ids), k=1)
        close = g[iu, ju] <= max_m
        order = np.argsort(g[iu, ju][close], kind="stable")
        pairs = [
            GapPair(a=ids[i], b=ids[j], gap_m=float(g[i, j]))
            for i, j in zip(iu[close][order], ju[close][order], strict=True)
        ]
        gd = g.copy()
        np.fill_diagonal(gd, np.inf)
        nn = np.argmin(gd, axis=1)
        nearest = [
            Nearest(id=ids[i], neighbour=ids[int(nn[i])], gap_m=float(gd[i, nn[i]]))
            if np.isfinite(gd[i, nn[i]])
            else nearest[i]
            for i in range(len(ids))
        ]
    return GapsOut(camera=cam_id, frame=state.frame, t=state.t, pairs=pairs, nearest=nearest)


async def _danger(request: Request, cam_id: str) -> dict[str, Any]:
    store = store_of(request)
    await exists_or_404(store, cam_id)
    snap = await store.get_danger_map(cam_id)
    if snap is None:
        raise HTTPException(404, f"no danger map for camera {cam_id!r} yet")
    return snap


@router.get(
    "/cameras/{cam_id}/danger-map",
    summary="Danger-map snapshot: road grid origin, cell size, values",
    description="`danger[iy][ix]` is the probability that two or more vehicles occupy the cell whose lower-left "
    "corner is `origin_m + (ix, iy) * cell_m` (metres on the road plane).",
)
async def danger_map(cam_id: CamId, request: Request) -> dict[str, Any]:
    return await _danger(request, cam_id)


@router.get(
    "/cameras/{cam_id}/danger-map.png",
    summary="Danger-map snapshot as a colour PNG (+x right, +y up)",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
async def danger_map_png(cam_id: CamId, request: Request) -> Response:
    snap = await _danger(request, cam_id)
    return Response(
        await run_in_threadpool(danger_png, snap), media_type="image/png", headers={"Cache-Control": "no-store"}
    )


@router.get("/cameras/{cam_id}/hotspots", summary="Hot spots: close calls accumulated on the road grid")
async def hotspots(
    cam_id: CamId, request: Request, top: int = Query(100, ge=1, le=10000, description="how many cells")
) -> dict[str, Any]:
    store = store_of(request)
    await exists_or_404(store, cam_id)
    return {"camera": cam_id, **(await store.hotspots(cam_id, top))}


@router.get(
    "/cameras/{cam_id}/frame.jpg",
    summary="The latest annotated frame",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}},
)
async def frame_jpg(cam_id: CamId, request: Request) -> Response:
    store = store_of(request)
    await exists_or_404(store, cam_id)
    jpeg = await store.get_frame_jpeg(cam_id)
    if jpeg is None:
        raise HTTPException(404, f"no frame for camera {cam_id!r} (no worker has published one recently)")
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


BOUNDARY = "crashcastframe"


@router.get(
    "/cameras/{cam_id}/stream.mjpg",
    summary="The annotated frames as an MJPEG stream (multipart/x-mixed-replace)",
    response_class=StreamingResponse,
    responses={200: {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {}}}},
)
async def stream_mjpg(
    cam_id: CamId,
    request: Request,
    fps: float = Query(25.0, gt=0, le=60, description="at most this many frames per second"),
    max_frames: int | None = Query(None, ge=1, description="end the stream after this many frames"),
) -> StreamingResponse:
    store = store_of(request)
    await exists_or_404(store, cam_id)

    async def gen() -> AsyncIterator[bytes]:
        last_seq, sent, period = -1, 0, 1.0 / fps
        while not await request.is_disconnected():
            t0 = time.monotonic()
            seq = await store.frame_seq(cam_id)
            if seq != last_seq:
                jpeg = await store.get_frame_jpeg(cam_id)
                if jpeg is not None:
                    last_seq = seq
                    head = f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n"
                    yield head.encode() + jpeg + b"\r\n"
                    sent += 1
                    if max_frames is not None and sent >= max_frames:
                        return
            await asyncio.sleep(max(0.0, period - (time.monotonic() - t0)))

    return StreamingResponse(gen(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")
