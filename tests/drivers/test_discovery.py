"""Device discovery across transports, with profile matching and a URL that opens each device."""

from __future__ import annotations

import asyncio

import pytest

from drivers.discovery import list_devices
from drivers.registry import open_source
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.fake_usb import FakeUsbBackend, FakeUsbDevice


def test_lists_hid_and_usb_with_profiles_and_urls() -> None:
    api = FakeHidApi([FakeHidDevice(0x1209, 0x0007, serial="HUB1"), FakeHidDevice(0x046D, 0xC52B)])
    backend = FakeUsbBackend([FakeUsbDevice(0x1209, 0x0008)])
    listing = list_devices(("hid", "usb"), hid_module=api, usb_backend=backend)
    found = {(d.kind, d.vid, d.pid): d for d in listing.devices}
    hub = found[("hid", 0x1209, 0x0007)]
    assert hub.profile == "s2-reference-hid" and hub.url == "hid://1209:0007?serial=HUB1"
    assert found[("hid", 0x046D, 0xC52B)].profile is None
    assert found[("usb", 0x1209, 0x0008)].profile == "s2-reference-usb"
    assert listing.errors == {}

    async def opens() -> None:
        src = open_source(hub.url, hid_module=api)
        await src.open()
        assert src.status.connected
        await src.close()

    asyncio.run(opens())


def test_a_missing_stack_is_reported_not_raised() -> None:
    class NoHid:
        def enumerate(self, vendor_id: int = 0, product_id: int = 0) -> list:
            raise OSError("hidapi is not available")

        def device(self) -> None:
            raise OSError("hidapi is not available")

    listing = list_devices(("hid",), hid_module=NoHid())  # type: ignore[arg-type]
    assert listing.devices == [] and "hidapi" in listing.errors["hid"]


def test_unknown_kind() -> None:
    with pytest.raises(ValueError, match="accepted: hid, serial, usb"):
        list_devices(("bluetooth",))
