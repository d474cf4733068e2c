"""A pyusb backend (`usb.backend.IBackend` subclass) emulating vendor-class tracker hubs.

pyusb's own `usb.core` code runs on top of it, so `drivers.usb.UsbSource(..., backend=...)` takes
the same paths as with libusb: descriptor parsing, string descriptors over control transfers,
configuration, interface claim, interrupt IN reads on endpoint 0x81. Each `FakeUsbDevice` is fed
from a thread-safe queue (one queued item = one transfer) and can be unplugged (reads fail with
ENODEV), made busy (claim fails with EBUSY) or permission-denied (open fails with EACCES).
"""

from __future__ import annotations

import errno
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core

ENDPOINT_IN = 0x81
_LIBUSB_ACCESS, _LIBUSB_NO_DEVICE, _LIBUSB_BUSY, _LIBUSB_TIMEOUT = -3, -4, -6, -7
_GET_DESCRIPTOR, _DESC_STRING = 0x06, 0x03
_LANGID_EN_US = 0x0409


def _error(message: str, code: int, err: int) -> usb.core.USBError:
    return usb.core.USBError(message, code, err)


class FakeUsbDevice:
    """The emulated hardware: descriptors, a transfer queue and fault switches."""

    def __init__(
        self,
        vendor_id: int,
        product_id: int,
        *,
        serial: str = "FAKEUSB1",
        product: str = "s2stream fake USB tracker",
        manufacturer: str = "s2stream",
        max_queue: int = 4096,
        bus: int = 1,
        address: int = 7,
    ) -> None:
        self.vendor_id, self.product_id = vendor_id, product_id
        self.strings = {1: manufacturer, 2: product, 3: serial}
        self.bus, self.address = bus, address
        self.plugged = True
        self.busy = False  # claim_interface fails with EBUSY
        self.permission_denied = False  # open fails with EACCES
        self.generation = 0
        self.claimed = False
        self.timeouts = 0  # interrupt reads that timed out with no data
        self._transfers: deque[bytes] = deque(maxlen=max_queue)
        self._cond = threading.Condition()

    @property
    def serial(self) -> str:
        return self.strings[3]

    def push_transfer(self, data: bytes) -> None:
        """Queue one interrupt transfer (normally one 37-byte pose payload)."""
        with self._cond:
            if self.plugged:
                self._transfers.append(bytes(data))
                self._cond.notify_all()

    push_payload = push_transfer  # a transfer is exactly one payload on this device

    def pending(self) -> int:
        with self._cond:
            return len(self._transfers)

    def unplug(self) -> None:
        with self._cond:
            self.plugged = False
            self.claimed = False
            self._transfers.clear()
            self._cond.notify_all()

    def replug(self) -> None:
        with self._cond:
            self.plugged = True
            self.generation += 1
            self._transfers.clear()
            self._cond.notify_all()

    def take(self, generation: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if not self.plugged or generation != self.generation:
                    raise _error(
                        "No such device (it may have been disconnected)",
                        _LIBUSB_NO_DEVICE,
                        errno.ENODEV,
                    )
                if self._transfers:
                    data = self._transfers.popleft()
                    self._cond.notify_all()
                    return data
                left = deadline - time.monotonic()
                if left <= 0:
                    self.timeouts += 1
                    raise usb.core.USBTimeoutError(
                        "Operation timed out", _LIBUSB_TIMEOUT, errno.ETIMEDOUT
                    )
                self._cond.wait(left)


class _Handle:
    def __init__(self, dev: FakeUsbDevice) -> None:
        self.dev, self.generation, self.configuration = dev, dev.generation, 0


class FakeUsbBackend(usb.backend.IBackend):
    """Backend serving `FakeUsbDevice`s: one configuration, one vendor interface, EP 0x81 IN."""

    def __init__(self, devices: Iterable[FakeUsbDevice] = ()) -> None:
        super().__init__()
        self.devices: list[FakeUsbDevice] = list(devices)

    def add(self, device: FakeUsbDevice) -> FakeUsbDevice:
        self.devices.append(device)
        return device

    # --- descriptors ----------------------------------------------------------------------------

    def enumerate_devices(self) -> Iterator[FakeUsbDevice]:
        return iter([d for d in self.devices if d.plugged])

    def get_device_descriptor(self, dev: FakeUsbDevice) -> SimpleNamespace:
        return SimpleNamespace(
            bLength=18,
            bDescriptorType=1,
            bcdUSB=0x0200,
            bDeviceClass=0xFF,
            bDeviceSubClass=0,
            bDeviceProtocol=0,
            bMaxPacketSize0=64,
            idVendor=dev.vendor_id,
            idProduct=dev.product_id,
            bcdDevice=0x0100,
            iManufacturer=1,
            iProduct=2,
            iSerialNumber=3,
            bNumConfigurations=1,
            address=dev.address,
            bus=dev.bus,
            port_number=1,
            port_numbers=(1,),
            speed=2,
        )

    def get_configuration_descriptor(self, dev: FakeUsbDevice, config: int) -> SimpleNamespace:
        return SimpleNamespace(
            bLength=9,
            bDescriptorType=2,
            wTotalLength=25,
            bNumInterfaces=1,
            bConfigurationValue=1,
            iConfiguration=0,
            bmAttributes=0x80,
            bMaxPower=50,
            extra_descriptors=[],
        )

    def get_interface_descriptor(
        self, dev: FakeUsbDevice, intf: int, alt: int, config: int
    ) -> SimpleNamespace:
        if intf != 0 or alt != 0:
            raise IndexError("fake device has one interface")
        return SimpleNamespace(
            bLength=9,
            bDescriptorType=4,
            bInterfaceNumber=0,
            bAlternateSetting=0,
            bNumEndpoints=1,
            bInterfaceClass=0xFF,
            bInterfaceSubClass=0,
            bInterfaceProtocol=0,
            iInterface=0,
            extra_descriptors=[],
        )

    def get_endpoint_descriptor(
        self, dev: FakeUsbDevice, ep: int, intf: int, alt: int, config: int
    ) -> SimpleNamespace:
        if ep != 0:
            raise IndexError("fake interface has one endpoint")
        return SimpleNamespace(
            bLength=7,
            bDescriptorType=5,
            bEndpointAddress=ENDPOINT_IN,
            bmAttributes=0x03,
            wMaxPacketSize=64,
            bInterval=1,
            bRefresh=0,
            bSynchAddress=0,
            extra_descriptors=[],
        )

    # --- handles --------------------------------------------------------------------------------

    def _live(self, handle: _Handle) -> FakeUsbDevice:
        if not handle.dev.plugged or handle.generation != handle.dev.generation:
            raise _error(
                "No such device (it may have been disconnected)", _LIBUSB_NO_DEVICE, errno.ENODEV
            )
        return handle.dev

    def open_device(self, dev: FakeUsbDevice) -> _Handle:
        if not dev.plugged:
            raise _error("No such device", _LIBUSB_NO_DEVICE, errno.ENODEV)
        if dev.permission_denied:
            raise _error("Access denied (insufficient permissions)", _LIBUSB_ACCESS, errno.EACCES)
        return _Handle(dev)

    def close_device(self, dev_handle: _Handle) -> None:
        dev_handle.dev.claimed = False

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        self._live(dev_handle)
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle: _Handle) -> int:
        self._live(dev_handle)
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        self._live(dev_handle)

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        dev = self._live(dev_handle)
        if dev.busy:
            raise _error("Resource busy", _LIBUSB_BUSY, errno.EBUSY)
        dev.claimed = True

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        self._live(dev_handle).claimed = False

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        pass

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        self._live(dev_handle)

    # --- transfers ------------------------------------------------------------------------------

    def intr_read(self, dev_handle: _Handle, ep: int, intf: int, buff: Any, timeout: int) -> int:
        dev = self._live(dev_handle)
        if ep != ENDPOINT_IN:
            raise _error("Pipe error", -9, errno.EPIPE)
        data = dev.take(dev_handle.generation, timeout / 1000)[: len(buff)]
        buff[: len(data)] = type(buff)(buff.typecode, data)
        return len(data)

    def ctrl_transfer(
        self,
        dev_handle: _Handle,
        bmRequestType: int,
        bRequest: int,
        wValue: int,
        wIndex: int,
        data: Any,
        timeout: int,
    ) -> int:
        dev = self._live(dev_handle)
        if bRequest != _GET_DESCRIPTOR or wValue >> 8 != _DESC_STRING:
            raise _error("Pipe error (request not supported by the fake)", -9, errno.EPIPE)
        index = wValue & 0xFF
        if index == 0:
            body = _LANGID_EN_US.to_bytes(2, "little")
        elif index in dev.strings:
            body = dev.strings[index].encode("utf-16-le")
        else:
            raise _error("Pipe error (no such string)", -9, errno.EPIPE)
        desc = bytes([len(body) + 2, _DESC_STRING]) + body
        desc = desc[: len(data)]
        data[: len(desc)] = type(data)(data.typecode, desc)
        return len(desc)
