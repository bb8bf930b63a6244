"""The devices resource: ``GET /v1/devices``."""

from __future__ import annotations

import anyio
from fastapi import APIRouter

from .deps import ServiceDep
from .schemas import Device, DeviceList, Error
from .security import Authorized

router = APIRouter(prefix="/v1", tags=["service"], dependencies=[Authorized])


@router.get(
    "/devices",
    operation_id="listDevices",
    summary="The OpenCL devices visible to the service, and which ones render",
    response_model=DeviceList,
    responses={
        401: {"model": Error, "description": "The service has a token and the request lacks it."},
        500: {"model": Error, "description": "An unexpected error."},
    },
)
async def list_devices(svc: ServiceDep) -> DeviceList:
    found = await anyio.to_thread.run_sync(svc.list_devices)
    selected = set(svc.selected_devices)
    return DeviceList(
        devices=[
            Device(
                platform=str(d.get("platform", "")),
                device=str(d.get("device", "")),
                type=str(d.get("type", "")),
                selected=f"{d.get('platform', '')}: {d.get('device', '')}" in selected
                if selected
                else bool(d.get("selected", False)),
            )
            for d in found
        ]
    )
