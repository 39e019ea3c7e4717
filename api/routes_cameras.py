"""Cameras: create/replace, list, read, delete, status; calibration upload and its preview."""

from __future__ import annotations

import base64
from typing import Any

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response
from fastapi.responses import Response as RawResponse
from pydantic import BaseModel, Field

from api.auth import require
from api.common import CamId, camera_or_404, store_of
from api.render import calibration_preview, decode_jpeg
from service.calibration import CalibrationError
from service.calibration_file import calibration_from_dict
from service.camera_config import CameraConfig, CameraStatus

router = APIRouter(tags=["cameras"])


class CameraOut(BaseModel):
    id: str
    version: int = Field(description="bumped on every change; workers apply a new version without restarting")
    config: CameraConfig


class CameraList(BaseModel):
    cameras: list[CameraOut]


class StatusOut(CameraStatus):
    camera: str
    lease_owner: str | None = Field(default=None, description="the worker holding this camera")


class CalibrationOut(BaseModel):
    camera: str
    version: int | None = None
    calibration: dict[str, Any] = Field(description="{vp1, vp2, pp, scale, focal} (focal in pixels)")
    preview_png_url: str
    preview_png_base64: str | None = None


CALIBRATION_EXAMPLES = {
    "vanishing points": {
        "value": {"vp1": [960.0, -400.0], "vp2": [-2800.0, 520.0], "pp": [640.0, 360.0], "scale": 0.05}
    },
    "line groups": {
        "value": {
            "lines_u": [[400, 700, 600, 300], [900, 700, 700, 300]],
            "lines_v": [[300, 650, 1000, 640], [350, 500, 950, 495]],
            "reference": {"points": [[640, 700], [640, 500]], "distance_m": 12.0},
            "image_size": [1280, 720],
        }
    },
}


@router.put(
    "/cameras/{cam_id}",
    response_model=CameraOut,
    summary="Create or replace a camera",
    responses={201: {"description": "created"}, 422: {"description": "invalid config or impossible calibration"}},
    dependencies=[Depends(require("operator"))],
)
async def put_camera(cam_id: CamId, cfg: CameraConfig, request: Request, response: Response) -> CameraOut:
    store = store_of(request)
    existed = await store.get_camera(cam_id) is not None
    version = await store.put_camera(cam_id, cfg)
    response.status_code = 200 if existed else 201
    return CameraOut(id=cam_id, version=version, config=cfg)


@router.get("/cameras", response_model=CameraList, summary="List cameras", dependencies=[Depends(require("viewer"))])
async def list_cameras(request: Request) -> CameraList:
    cams = await store_of(request).list_cameras()
    return CameraList(cameras=[CameraOut(id=i, version=v, config=c) for i, c, v in cams])


@router.get(
    "/cameras/{cam_id}", response_model=CameraOut, summary="Read a camera", dependencies=[Depends(require("viewer"))]
)
async def get_camera(cam_id: CamId, request: Request) -> CameraOut:
    cfg, version = await camera_or_404(store_of(request), cam_id)
    return CameraOut(id=cam_id, version=version, config=cfg)


@router.delete(
    "/cameras/{cam_id}", status_code=204, summary="Delete a camera", dependencies=[Depends(require("operator"))]
)
async def delete_camera(cam_id: CamId, request: Request) -> Response:
    store = store_of(request)
    await camera_or_404(store, cam_id)
    await store.delete_camera(cam_id)
    return Response(status_code=204)


@router.get(
    "/cameras/{cam_id}/status",
    response_model=StatusOut,
    summary="Camera status: online, fps, dropped frames, last frame time, frame age",
    dependencies=[Depends(require("viewer"))],
)
async def camera_status(cam_id: CamId, request: Request) -> StatusOut:
    store = store_of(request)
    await camera_or_404(store, cam_id)
    st = await store.get_status(cam_id) or CameraStatus(online=False, error="no worker has reported yet", updated_at=0)
    return StatusOut(**st.model_dump(), camera=cam_id, lease_owner=await store.lease_owner(cam_id))


async def _frame_and_size(request: Request, cam_id: str) -> tuple[Any, tuple[int, int] | None]:
    frame = decode_jpeg(await store_of(request).get_frame_jpeg(cam_id))
    return frame, None if frame is None else (int(frame.shape[1]), int(frame.shape[0]))


def _preview_url(cam_id: str) -> str:
    return f"/api/v1/cameras/{cam_id}/calibration/preview.png"


@router.put(
    "/cameras/{cam_id}/calibration",
    response_model=CalibrationOut,
    summary="Upload a calibration (vanishing points, or line groups and a reference length)",
    description="Returns the resolved calibration with its focal length, or 422 with the reason it is impossible. "
    "Without `pp` / `image_size` the principal point is the centre of the camera's latest frame. "
    "`?preview=base64` also returns the preview PNG inline.",
    responses={404: {"description": "unknown camera"}, 422: {"description": "impossible calibration, with the reason"}},
    dependencies=[Depends(require("operator"))],
)
async def put_calibration(
    cam_id: CamId,
    request: Request,
    body: dict[str, Any] = Body(..., openapi_examples=CALIBRATION_EXAMPLES),
    preview: str | None = Query(None, pattern="^(base64|url)$", description="'base64' to inline the preview PNG"),
) -> CalibrationOut:
    store = store_of(request)
    cfg, _ = await camera_or_404(store, cam_id)
    frame, size = await _frame_and_size(request, cam_id)
    try:
        cal = calibration_from_dict(body, size)
    except CalibrationError as err:
        raise HTTPException(422, f"impossible calibration: {err}") from None
    new = cfg.model_copy(update={"calibration": cal.to_dict()})
    version = await store.put_camera(cam_id, new)
    out = CalibrationOut(
        camera=cam_id, version=version, calibration=cal.to_dict(), preview_png_url=_preview_url(cam_id)
    )
    if preview == "base64":
        out.preview_png_base64 = base64.b64encode(calibration_preview(frame, cal)).decode()
    return out


@router.get(
    "/cameras/{cam_id}/calibration",
    response_model=CalibrationOut,
    summary="The camera's calibration",
    dependencies=[Depends(require("viewer"))],
)
async def get_calibration(cam_id: CamId, request: Request) -> CalibrationOut:
    cfg, version = await camera_or_404(store_of(request), cam_id)
    if cfg.calibration is None:
        raise HTTPException(404, f"camera {cam_id!r} has no calibration: PUT /api/v1/cameras/{cam_id}/calibration")
    return CalibrationOut(
        camera=cam_id, version=version, calibration=cfg.calibration, preview_png_url=_preview_url(cam_id)
    )


@router.get(
    "/cameras/{cam_id}/calibration/preview.png",
    summary="The metre grid drawn into the latest frame (black frame if none yet)",
    response_class=RawResponse,
    responses={200: {"content": {"image/png": {}}}},
    dependencies=[Depends(require("viewer"))],
)
async def calibration_preview_png(cam_id: CamId, request: Request) -> RawResponse:
    cfg, _ = await camera_or_404(store_of(request), cam_id)
    cal = cfg.calibration_obj()
    if cal is None:
        raise HTTPException(404, f"camera {cam_id!r} has no calibration yet")
    frame, _ = await _frame_and_size(request, cam_id)
    return RawResponse(calibration_preview(frame, cal), media_type="image/png", headers={"Cache-Control": "no-store"})
