"""`GET /v1/devices`: trackers on every transport (HID, serial, USB), each with a source URL."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter

from drivers.discovery import list_devices
from service.deps import AdminAuth, ManagerDep
from service.responses import DeviceInfo, DeviceList

router = APIRouter(prefix="/v1/devices", tags=["devices"], dependencies=[AdminAuth])


@router.get("", response_model=DeviceList)
async def devices(manager: ManagerDep) -> DeviceList:
    inject = manager.source_inject
    listing = await asyncio.to_thread(
        list_devices, hid_module=inject.get("hid_module"), usb_backend=inject.get("usb_backend")
    )
    found = [DeviceInfo.model_validate(d.as_dict()) for d in listing.devices]
    return DeviceList(devices=found, errors=listing.errors)
