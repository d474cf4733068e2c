"""A fake hidapi: `FakeHidApi` stands in for the `hid` module, `FakeHidDevice` for the hardware.

The real driver (`drivers.hid.HidSource(..., hid_module=FakeHidApi(...))`) runs unchanged against
it. Tests and the replay player push input reports into a device's thread-safe queue; `unplug()`
makes open fail and reads on open handles raise OSError like hidapi does, `replug()` brings the
device back (a handle opened before the unplug stays dead, as a hidraw fd does).

    dev = FakeHidDevice(0x1209, 0x0007, serial="T1")
    api = FakeHidApi([dev])
    dev.push_payload(pack_pose(...))      # input report 1 + payload
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from typing import Any


class FakeHidDevice:
    """The emulated hardware: an input-report queue, feature reports, a log of output reports."""

    def __init__(
        self,
        vendor_id: int,
        product_id: int,
        *,
        serial: str = "FAKE0001",
        path: bytes | None = None,
        product: str = "s2stream fake tracker",
        manufacturer: str = "s2stream",
        usage_page: int = 0xFF00,
        max_queue: int = 4096,
    ) -> None:
        self.vendor_id, self.product_id = vendor_id, product_id
        self.serial, self.product, self.manufacturer = serial, product, manufacturer
        self.path = path or f"fake-hid-{vendor_id:04x}:{product_id:04x}-{serial}".encode()
        self.usage_page = usage_page
        self.plugged = True
        self.generation = 0  # bumps on every replug: stale handles notice
        self.feature_reports: dict[int, bytes] = {}
        self.written: list[bytes] = []  # output reports received (e.g. haptics)
        self.opens = 0
        self._reports: deque[bytes] = deque(maxlen=max_queue)
        self._cond = threading.Condition()

    # --- test / player side ---------------------------------------------------------------------

    def push_report(self, report: bytes) -> None:
        """Queue one raw input report (report id first); dropped while unplugged."""
        with self._cond:
            if self.plugged:
                self._reports.append(bytes(report))
                self._cond.notify_all()

    def push_payload(self, payload: bytes, report_id: int = 1) -> None:
        self.push_report(bytes([report_id]) + payload)

    def pending(self) -> int:
        with self._cond:
            return len(self._reports)

    def wait_drained(self, timeout_s: float = 5.0) -> bool:
        """Block until the reader has taken every queued report (or the timeout passes)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._reports:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def unplug(self) -> None:
        with self._cond:
            self.plugged = False
            self._reports.clear()
            self._cond.notify_all()

    def replug(self) -> None:
        with self._cond:
            self.plugged = True
            self.generation += 1
            self._reports.clear()
            self._cond.notify_all()

    def info(self) -> dict[str, Any]:
        """The dict hidapi's `enumerate()` returns for this device."""
        return {
            "path": self.path,
            "vendor_id": self.vendor_id,
            "product_id": self.product_id,
            "serial_number": self.serial,
            "release_number": 0x0100,
            "manufacturer_string": self.manufacturer,
            "product_string": self.product,
            "usage_page": self.usage_page,
            "usage": 0x0001,
            "interface_number": 0,
            "bus_type": 1,
        }

    # --- handle side ----------------------------------------------------------------------------

    def _take(self, generation: int, timeout_s: float | None) -> bytes | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while True:
                if not self.plugged or self.generation != generation:
                    raise OSError("read error")
                if self._reports:
                    report = self._reports.popleft()
                    self._cond.notify_all()
                    return report
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)


class FakeHidHandle:
    """Same methods as hidapi's `hid.device` (the cython-hidapi interface)."""

    def __init__(self, api: FakeHidApi) -> None:
        self._api = api
        self._dev: FakeHidDevice | None = None
        self._generation = -1
        self._nonblocking = False

    def _bind(self, dev: FakeHidDevice | None) -> None:
        if dev is None or not dev.plugged:
            raise OSError("open failed")
        self._dev, self._generation = dev, dev.generation
        dev.opens += 1

    def open(
        self, vendor_id: int = 0, product_id: int = 0, serial_number: str | None = None
    ) -> None:
        self._bind(self._api.find(vendor_id, product_id, serial_number))

    def open_path(self, path: bytes) -> None:
        self._bind(next((d for d in self._api.devices if d.path == path), None))

    def _device(self) -> FakeHidDevice:
        dev = self._dev
        if dev is None:
            raise ValueError("not open")  # hidapi raises ValueError on a closed device
        if not dev.plugged or dev.generation != self._generation:
            raise OSError("read error")
        return dev

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        dev = self._device()
        if timeout_ms > 0:
            timeout: float | None = timeout_ms / 1000
        else:
            timeout = 0.0 if self._nonblocking and timeout_ms == 0 else None
        report = dev._take(self._generation, timeout)
        return [] if report is None else list(report[:max_length])

    def write(self, buff: Sequence[int] | bytes) -> int:
        dev = self._device()
        dev.written.append(bytes(buff))
        return len(buff)

    def send_feature_report(self, buff: Sequence[int] | bytes) -> int:
        dev = self._device()
        data = bytes(buff)
        dev.feature_reports[data[0]] = data
        return len(data)

    def get_feature_report(self, report_num: int, max_length: int) -> list[int]:
        dev = self._device()
        if report_num not in dev.feature_reports:
            raise OSError("read error")
        return list(dev.feature_reports[report_num][:max_length])

    def set_nonblocking(self, v: bool | int) -> int:
        self._nonblocking = bool(v)
        return 0

    def get_serial_number_string(self) -> str:
        return self._device().serial

    def get_product_string(self) -> str:
        return self._device().product

    def get_manufacturer_string(self) -> str:
        return self._device().manufacturer

    def error(self) -> str:
        return ""

    def close(self) -> None:
        self._dev = None


class FakeHidApi:
    """Stands in for the `hid` module: `device()` gives a handle, `enumerate()` lists devices."""

    def __init__(self, devices: Iterable[FakeHidDevice] = ()) -> None:
        self.devices: list[FakeHidDevice] = list(devices)

    def add(self, device: FakeHidDevice) -> FakeHidDevice:
        self.devices.append(device)
        return device

    def device(self) -> FakeHidHandle:
        return FakeHidHandle(self)

    def find(self, vid: int, pid: int, serial: str | None = None) -> FakeHidDevice | None:
        for d in self.devices:
            same_ids = (d.vendor_id, d.product_id) == (vid, pid)
            if same_ids and serial in (None, d.serial) and d.plugged:
                return d
        return None

    def enumerate(self, vendor_id: int = 0, product_id: int = 0) -> list[dict[str, Any]]:
        return [
            d.info()
            for d in self.devices
            if d.plugged and vendor_id in (0, d.vendor_id) and product_id in (0, d.product_id)
        ]
