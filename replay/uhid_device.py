"""A real kernel HID device made through uhid (hid-tools), for `s2stream replay --as hid`.

Where /dev/uhid exists and is writable, replaying "as hid" creates a kernel HID device with the
reference tracker's report descriptor, so the REAL hidapi (and any other process) sees a tracker
and our HID driver reads it unchanged. Elsewhere (containers, this CI) the caller falls back to the
in-process fake hidapi device and says why.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any

from drivers.hid import report_descriptor
from drivers.protocol import PosePayload, pack_pose

UHID = Path("/dev/uhid")
BUS_USB = 0x03
INPUT_REPORT_ID = b"\x01"


def uhid_unavailable_reason(uhid: Path = UHID) -> str | None:
    """Why a uhid device cannot be made here, or None when it can."""
    if not uhid.exists():
        return f"{uhid} does not exist (no uhid kernel module)"
    if not os.access(uhid, os.W_OK):
        return f"{uhid} is not writable by this user"
    try:
        importlib.import_module("hidtools.uhid")
    except ImportError:
        return "hid-tools is not installed (pip install 's2stream[uhid]')"
    return None


class UhidSink:
    """A `replay.player.Sink`: each payload becomes input report 1 of a kernel HID device."""

    def __init__(self, vid: int, pid: int, name: str = "s2stream replay tracker") -> None:
        uhid: Any = importlib.import_module("hidtools.uhid")
        self._cls = uhid.UHIDDevice
        dev = self._cls()
        dev.name = name
        dev.info = (BUS_USB, vid, pid)
        dev.phys = "s2stream/replay"
        dev.rdesc = list(report_descriptor())
        dev.create_kernel_device()
        self._dev = dev

    def send(self, payload: PosePayload) -> None:
        self._cls.dispatch(0)  # let the kernel's open/close requests through before the report
        self._dev.call_input_event(INPUT_REPORT_ID + pack_pose(payload))

    def close(self) -> None:
        self._dev.destroy()

    def __enter__(self) -> UhidSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
