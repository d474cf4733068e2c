"""Enumerate trackers on every transport (HID, serial, USB) with the profile that matches each.

Used by `s2stream devices` and the service's devices route. A transport whose stack is missing
(no libusb, no hidapi) does not hide the others: its problem is reported in `errors`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from drivers.hid import HidApi, enumerate_hid
from drivers.profiles import Profile, load_profiles
from drivers.serialport import enumerate_serial
from drivers.usb import enumerate_usb

KINDS = ("hid", "serial", "usb")


@dataclass(frozen=True)
class FoundDevice:
    kind: str
    vid: int | None
    pid: int | None
    name: str  # product string / port description
    location: str  # hidraw path, serial port, or bus/address
    serial: str
    profile: str | None  # matching profile name
    url: str  # a source URL that opens it

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Listing:
    devices: list[FoundDevice] = field(default_factory=list)
    errors: dict[str, str] = field(default_factory=dict)  # kind → why it could not be listed


def _match(profiles: list[Profile], kind: str, vid: int | None, pid: int | None) -> str | None:
    return next((p.name for p in profiles if p.matches(kind, vid, pid)), None)


def _hid(profiles: list[Profile], hid_module: HidApi | None) -> list[FoundDevice]:
    out = []
    for d in enumerate_hid(hid_module):
        url = f"hid://{d.vid:04x}:{d.pid:04x}" + (f"?serial={d.serial}" if d.serial else "")
        out.append(
            FoundDevice(
                "hid",
                d.vid,
                d.pid,
                d.product,
                d.path.decode(errors="replace"),
                d.serial,
                _match(profiles, "hid", d.vid, d.pid),
                url,
            )
        )
    return out


def _serial(profiles: list[Profile]) -> list[FoundDevice]:
    out = []
    for p in enumerate_serial():
        profile = _match(profiles, "serial", p.vid, p.pid)
        protocol = next((x.protocol for x in profiles if x.name == profile), "cobs")
        url = f"serial://{p.device}?protocol={protocol}"
        out.append(
            FoundDevice("serial", p.vid, p.pid, p.description, p.device, p.serial, profile, url)
        )
    return out


def _usb(profiles: list[Profile], backend: Any) -> list[FoundDevice]:
    out = []
    for d in enumerate_usb(backend):
        where = f"bus {d.bus} address {d.address}"
        url = f"usb://{d.vid:04x}:{d.pid:04x}"
        out.append(
            FoundDevice(
                "usb",
                d.vid,
                d.pid,
                f"class 0x{d.device_class:02x}",
                where,
                "",
                _match(profiles, "usb", d.vid, d.pid),
                url,
            )
        )
    return out


def list_devices(
    kinds: tuple[str, ...] = KINDS, *, hid_module: HidApi | None = None, usb_backend: Any = None
) -> Listing:
    profiles = load_profiles()
    listing = Listing()
    for kind in kinds:
        try:
            if kind == "hid":
                listing.devices += _hid(profiles, hid_module)
            elif kind == "serial":
                listing.devices += _serial(profiles)
            elif kind == "usb":
                listing.devices += _usb(profiles, usb_backend)
            else:
                raise ValueError(f"unknown device kind {kind!r}; accepted: {', '.join(KINDS)}")
        except OSError as exc:
            listing.errors[kind] = str(exc)
    return listing
