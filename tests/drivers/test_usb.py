"""USB source through pyusb's real core on the fake backend: reads, errors, hot-plug."""

from __future__ import annotations

import asyncio
import errno

import pytest
import usb.core

from drivers.base import ErrorKind
from drivers.device import Backoff, SourceOptions
from drivers.protocol import pack_pose
from drivers.usb import UsbSource, describe_usb_error, enumerate_usb, udev_rule
from replay.fake_usb import FakeUsbBackend, FakeUsbDevice
from tests.drivers.harness import eventually, pose, take

VID, PID = 0x1209, 0x0001
FAST = SourceOptions(backoff=Backoff(0.001, 0.004), read_timeout_s=0.01)


def make(serial: str | None = None) -> tuple[FakeUsbDevice, FakeUsbBackend, UsbSource]:
    dev = FakeUsbDevice(VID, PID, serial="U1")
    backend = FakeUsbBackend([dev])
    return dev, backend, UsbSource(VID, PID, serial=serial, options=FAST, backend=backend)


def test_each_transfer_is_one_payload_and_wrong_sizes_count_as_length() -> None:
    async def main() -> None:
        dev, _, src = make(serial="U1")
        await src.open()
        assert dev.claimed
        dev.push_transfer(pack_pose(pose(1, 10))[:-1])
        dev.push_transfer(pack_pose(pose(2, 20)) + b"\x00")
        dev.push_transfer(pack_pose(pose(3, 30)))
        (sample,) = await take(src, 1)
        assert sample.seq == 3
        assert src.status.errors[ErrorKind.LENGTH] == 2
        await src.close()
        assert not dev.claimed

    asyncio.run(main())


def test_read_timeouts_are_not_errors() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        reader = asyncio.ensure_future(take(src, 1))
        await eventually(lambda: dev.timeouts >= 3)  # reads time out with no data
        dev.push_transfer(pack_pose(pose(4, 40)))
        assert (await reader)[0].seq == 4
        assert sum(src.status.errors.values()) == 0 and src.status.connected
        await src.close()

    asyncio.run(main())


def test_serial_number_selects_device_via_string_descriptors() -> None:
    async def main() -> None:
        backend = FakeUsbBackend(
            [FakeUsbDevice(VID, PID, serial="X"), FakeUsbDevice(VID, PID, serial="Y")]
        )
        src = UsbSource(VID, PID, serial="Y", options=FAST, backend=backend)
        await src.open()
        assert [d.claimed for d in backend.devices] == [False, True]
        await src.close()

    asyncio.run(main())


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda d: setattr(d, "permission_denied", True), "udev rule"),
        (lambda d: setattr(d, "busy", True), "busy"),
        (lambda d: d.unplug(), "no USB device 1209:0001 found"),
    ],
)
def test_open_errors_are_explained(setup: object, message: str) -> None:
    async def main() -> None:
        dev, _, src = make()
        setup(dev)  # type: ignore[operator]
        with pytest.raises(OSError, match=message):
            await src.open()

    asyncio.run(main())


def test_permission_message_carries_the_rule_to_add() -> None:
    exc = usb.core.USBError("Access denied", -3, errno.EACCES)
    text = describe_usb_error(exc, 0x1209, 0x0008)
    assert udev_rule(0x1209, 0x0008) in text
    assert 'ATTRS{idVendor}=="1209", ATTRS{idProduct}=="0008"' in text
    assert "udevadm" in text


def test_missing_libusb_is_explained() -> None:
    text = describe_usb_error(usb.core.NoBackendError("No backend available"), 0, 0)
    assert "libusb" in text and "apt-get install libusb-1.0-0" in text


def test_hot_plug_unplug_replug() -> None:
    async def main() -> None:
        dev, _, src = make()
        await src.open()
        dev.push_transfer(pack_pose(pose(1, 10)))
        await take(src, 1)
        reader = asyncio.ensure_future(take(src, 1))
        dev.unplug()
        await eventually(lambda: not src.status.connected)
        assert src.status.errors[ErrorKind.DISCONNECT] == 1
        dev.replug()
        await eventually(lambda: src.status.connected)
        dev.push_transfer(pack_pose(pose(0, 5)))
        assert (await reader)[0].seq == 0
        assert src.status.reconnects == 1
        await src.close()

    asyncio.run(main())


def test_enumerate_usb_with_a_backend() -> None:
    backend = FakeUsbBackend([FakeUsbDevice(VID, PID)])
    (info,) = enumerate_usb(backend)
    assert (info.vid, info.pid, info.device_class) == (VID, PID, 0xFF)
