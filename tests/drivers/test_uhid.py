"""The HID driver against a REAL kernel HID device made with uhid (hid-tools), read through the
real hidapi. Needs /dev/uhid with write access and the `hid-tools` package; skips cleanly (with
the reason) anywhere else, e.g. containers and CI runners without the uhid module."""

from __future__ import annotations

import asyncio
import importlib
import os
from pathlib import Path
from typing import Any

import pytest

from drivers.hid import HidSource, enumerate_hid, report_descriptor
from drivers.protocol import pack_pose
from tests.drivers.harness import eventually, pose, take

UHID = Path("/dev/uhid")
VID, PID = 0x1209, 0x0001


def _uhid_device_class() -> Any:
    if not UHID.exists():
        pytest.skip("/dev/uhid does not exist (no uhid kernel module here): uhid test skipped")
    if not os.access(UHID, os.W_OK):
        pytest.skip("/dev/uhid is not writable by this user: uhid test skipped")
    try:
        return importlib.import_module("hidtools.uhid").UHIDDevice
    except ImportError:
        pytest.skip("hid-tools is not installed (pip install hid-tools): uhid test skipped")


def test_real_kernel_hid_device_through_hidapi() -> None:
    uhid_device = _uhid_device_class()
    dev = uhid_device()
    dev.name = "s2stream uhid test tracker"
    dev.info = (0x03, VID, PID)  # bus USB
    dev.phys = "s2stream/uhid0"
    dev.rdesc = list(report_descriptor())
    dev.create_kernel_device()
    try:

        async def main() -> None:
            await eventually(lambda: any((d.vid, d.pid) == (VID, PID) for d in enumerate_hid()))
            src = HidSource(VID, PID)
            await src.open()
            reader = asyncio.ensure_future(take(src, 3))
            for i in range(3):
                uhid_device.dispatch(0.01)  # let the kernel's open/close events through
                dev.call_input_event(b"\x01" + pack_pose(pose(i, 1000 * (i + 1))))
            assert [s.seq for s in await reader] == [0, 1, 2]
            await src.close()

        asyncio.run(main())
    finally:
        dev.destroy()
