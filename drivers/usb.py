"""Vendor-class USB trackers via pyusb: interrupt IN endpoint 0x81, one pose payload per transfer.

The pyusb backend is injectable (tests pass `replay.fake_usb.FakeUsbBackend`); the default is
libusb-1.0 through pyusb. libusb errors become clear messages: libusb missing, permission denied
(with the udev rule to add), device busy; a read timeout is not an error.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
from dataclasses import dataclass
from typing import Any

from drivers.base import SourceInfo, TrackerSample
from drivers.device import DeviceSource, SourceOptions
from drivers.protocol import ProtocolError, unpack_pose

ENDPOINT_IN = 0x81
MAX_TRANSFER = 64


def udev_rule(vid: int, pid: int) -> str:
    return (
        f'SUBSYSTEM=="usb", ATTRS{{idVendor}}=="{vid:04x}", ATTRS{{idProduct}}=="{pid:04x}", '
        'MODE="0660", TAG+="uaccess"'
    )


def _usb() -> tuple[Any, Any]:
    core = importlib.import_module("usb.core")
    util = importlib.import_module("usb.util")
    return core, util


def describe_usb_error(exc: BaseException, vid: int, pid: int) -> str:
    """A user-facing explanation of a pyusb/libusb failure for device vid:pid."""
    core, _ = _usb()
    ident = f"{vid:04x}:{pid:04x}"
    if isinstance(exc, core.NoBackendError):
        return (
            "pyusb found no libusb backend: install libusb-1.0 "
            "(Debian/Ubuntu: apt-get install libusb-1.0-0; macOS: brew install libusb)"
        )
    code = getattr(exc, "errno", None)
    if code == errno.EACCES:
        return (
            f"permission denied opening USB device {ident}. Add a udev rule, e.g. in "
            f"/etc/udev/rules.d/70-s2stream.rules:\n  {udev_rule(vid, pid)}\nthen run "
            "'sudo udevadm control --reload-rules && sudo udevadm trigger' and replug"
        )
    if code == errno.EBUSY:
        return (
            f"USB device {ident} is busy: another program or a kernel driver has claimed "
            "its interface (close other tracker software)"
        )
    if code == errno.ENODEV:
        return f"USB device {ident} is gone (unplugged)"
    return f"USB error on device {ident}: {exc}"


class UsbSource(DeviceSource):
    def __init__(
        self,
        vid: int,
        pid: int,
        *,
        serial: str | None = None,
        url: str = "",
        options: SourceOptions | None = None,
        backend: Any = None,
        endpoint: int = ENDPOINT_IN,
        interface: int = 0,
    ) -> None:
        ids = {"vid": f"{vid:04x}", "pid": f"{pid:04x}"}
        if serial:
            ids["serial"] = serial
        super().__init__(
            SourceInfo("usb", url or f"usb://{vid:04x}:{pid:04x}", ids), options or SourceOptions()
        )
        self._vid, self._pid, self._serial = vid, pid, serial
        self._backend, self._endpoint, self._interface = backend, endpoint, interface
        self._dev: Any = None

    def _connect(self) -> None:
        core, util = _usb()
        try:
            dev = self._find(core)
            if dev is None:
                raise OSError(f"no USB device {self._vid:04x}:{self._pid:04x} found")
            self._claim(dev, util)
        except core.USBError as exc:
            raise OSError(exc.errno, describe_usb_error(exc, self._vid, self._pid)) from None
        except core.NoBackendError as exc:
            raise OSError(describe_usb_error(exc, self._vid, self._pid)) from None
        self._dev = dev

    def _find(self, core: Any) -> Any:
        def wanted(d: Any) -> bool:
            return self._serial is None or d.serial_number == self._serial

        return core.find(
            idVendor=self._vid, idProduct=self._pid, backend=self._backend, custom_match=wanted
        )

    def _claim(self, dev: Any, util: Any) -> None:
        try:
            if dev.is_kernel_driver_active(self._interface):
                dev.detach_kernel_driver(self._interface)
        except NotImplementedError:  # backends without kernel-driver support (non-Linux)
            pass
        dev.set_configuration()
        util.claim_interface(dev, self._interface)

    def _disconnect(self) -> None:
        dev, self._dev = self._dev, None
        if dev is None:
            return
        core, util = _usb()
        with contextlib.suppress(core.USBError):  # unplugged: nothing left to release
            util.release_interface(dev, self._interface)
        util.dispose_resources(dev)

    def _read(self) -> bytes | None:
        core, _ = _usb()
        if self._dev is None:
            raise OSError("USB device not open")
        timeout_ms = max(1, int(self.options.read_timeout_s * 1000))
        try:
            data = self._dev.read(self._endpoint, MAX_TRANSFER, timeout_ms)
        except core.USBTimeoutError:
            return None
        except core.USBError as exc:
            raise OSError(exc.errno, describe_usb_error(exc, self._vid, self._pid)) from None
        return bytes(data)

    def _decode(self, data: bytes, t_host_ns: int) -> list[TrackerSample]:
        try:
            payload = unpack_pose(data)
        except ProtocolError as exc:
            self._validator.protocol_fault(exc)
            return []
        sample = self._validator.accept(payload, t_host_ns)
        return [] if sample is None else [sample]


@dataclass(frozen=True)
class UsbDeviceInfo:
    vid: int
    pid: int
    bus: int | None
    address: int | None
    device_class: int


def enumerate_usb(backend: Any = None) -> list[UsbDeviceInfo]:
    """All USB devices pyusb sees; raises OSError with a clear message when libusb is missing."""
    core, _ = _usb()
    try:
        devices = list(core.find(find_all=True, backend=backend))
    except core.NoBackendError as exc:
        raise OSError(describe_usb_error(exc, 0, 0)) from None
    return [
        UsbDeviceInfo(d.idVendor, d.idProduct, d.bus, d.address, d.bDeviceClass) for d in devices
    ]
