"""`GET /v1/devices`: trackers on every transport (HID, serial, USB), each with a source URL."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter

from drivers.discovery import list_devices
from service.deps import AdminAuth, ManagerDep

router = APIRouter(prefix="/v1/devices", tags=["devices"], dependencies=[AdminAuth])


@router.get("")
async def devices(manager: ManagerDep) -> dict[str, Any]:
    inject = manager.source_inject
    listing = await asyncio.to_thread(
        list_devices, hid_module=inject.get("hid_module"), usb_backend=inject.get("usb_backend")
    )
    return {"devices": [d.as_dict() for d in listing.devices], "errors": listing.errors}
