"""URL → source factories for the built-in schemes (registered in `drivers.registry`)."""

from __future__ import annotations

from typing import Any

from drivers.base import TrackerSource
from drivers.hid import HidApi, HidSource
from drivers.ingest import DEFAULT_MAX_QUEUE, IngestSource
from drivers.serialport import DEFAULT_BAUD, PROTOCOLS, SerialSource, enumerate_serial
from drivers.urls import SourceUrl, resolve_profile, source_options
from drivers.usb import UsbSource

HID_OPTIONS = ("serial", "path", "rate")
SERIAL_OPTIONS = ("baud", "protocol")
USB_OPTIONS = ("serial",)
INGEST_OPTIONS = ("queue",)


def hid_factory(url: SourceUrl, *, hid_module: HidApi | None = None) -> TrackerSource:
    path = url.options.get("path")
    if url.target:
        vid, pid = url.vid_pid()
    elif path:
        vid, pid = 0, 0  # opened by path; the profile cannot be matched by id
    else:
        raise ValueError(f"{url.raw}: give VID:PID (hid://1209:0007) or ?path=…")
    profile = resolve_profile(url, "hid", vid, pid)
    config = dict(profile.config) if profile else {}
    rate = url.int_option("rate")
    if rate is not None:
        config["rate_hz"] = rate
    return HidSource(
        vid,
        pid,
        serial=url.options.get("serial") or None,
        path=path.encode() if path else None,
        url=url.raw,
        options=source_options(url, profile),
        config=config,
        hid_module=hid_module,
    )


def _port_ids(port: str) -> tuple[int | None, int | None]:
    """USB VID/PID of a serial port's adapter, to match a profile; (None, None) if unknown."""
    try:
        for info in enumerate_serial():
            if info.device == port:
                return info.vid, info.pid
    except OSError:
        pass
    return None, None


def serial_factory(url: SourceUrl) -> TrackerSource:
    if not url.target:
        raise ValueError(f"{url.raw}: give a port, e.g. serial:///dev/ttyUSB0")
    profile = resolve_profile(url, "serial", *_port_ids(url.target))
    protocol = url.options.get("protocol") or (profile.protocol if profile else "cobs")
    if protocol not in PROTOCOLS:
        raise ValueError(f"{url.raw}: protocol={protocol!r}; accepted: {', '.join(PROTOCOLS)}")
    baud = url.int_option("baud")
    if baud is None:
        baud = int((profile.config if profile else {}).get("baud", DEFAULT_BAUD))
    return SerialSource(
        url.target,
        baud=baud,
        protocol=protocol,
        url=url.raw,
        options=source_options(url, profile),
    )


def usb_factory(url: SourceUrl, *, usb_backend: Any = None) -> TrackerSource:
    vid, pid = url.vid_pid()
    profile = resolve_profile(url, "usb", vid, pid)
    return UsbSource(
        vid,
        pid,
        serial=url.options.get("serial") or None,
        url=url.raw,
        options=source_options(url, profile),
        backend=usb_backend,
    )


def ingest_factory(url: SourceUrl) -> TrackerSource:
    queue = url.int_option("queue")
    return IngestSource(
        url=url.raw,
        name=url.target,
        max_queue=DEFAULT_MAX_QUEUE if queue is None else queue,
        options=source_options(url, None),
    )
