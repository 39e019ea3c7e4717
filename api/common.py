"""Shared bits of the routes: the camera-id path parameter and lookups that 404 clearly."""

from __future__ import annotations

from typing import Annotated

from fastapi import HTTPException, Path, Request

from service.camera_config import CAMERA_ID_HELP, CameraConfig
from service.store import AsyncStore

CAM_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
CamId = Annotated[str, Path(pattern=CAM_ID_PATTERN, description=f"camera id: {CAMERA_ID_HELP}")]


def store_of(request: Request) -> AsyncStore:
    return request.app.state.store


async def camera_or_404(store: AsyncStore, cam_id: str) -> tuple[CameraConfig, int]:
    found = await store.get_camera(cam_id)
    if found is None:
        raise HTTPException(404, f"unknown camera {cam_id!r}: create it with PUT /api/v1/cameras/{cam_id}")
    return found


async def exists_or_404(store: AsyncStore, cam_id: str) -> None:
    """Like `camera_or_404` without reading (and validating) the config: for the hot read paths."""
    if not await store.camera_exists(cam_id):
        raise HTTPException(404, f"unknown camera {cam_id!r}: create it with PUT /api/v1/cameras/{cam_id}")
