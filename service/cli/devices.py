"""`s2stream devices`: list HID, serial and USB devices with the profile that matches each."""

from __future__ import annotations

import argparse
import json

from drivers.discovery import KINDS, Listing, list_devices


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "devices",
        help="list tracker devices (HID, serial, USB) and matching profiles",
        description=(
            "Enumerate HID devices (hidapi), serial ports (pyserial) and USB devices (pyusb), "
            "show which device profile matches each and a source URL that opens it."
        ),
    )
    p.add_argument(
        "--kind", choices=KINDS, action="append", help="only this transport (repeatable)"
    )
    p.add_argument("--all", action="store_true", help="also list devices no profile matches")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    listing = list_devices(tuple(args.kind or KINDS))
    if not args.all:
        # Serial ports are few and usually trackers or boards: always show them.
        listing.devices = [d for d in listing.devices if d.profile or d.kind == "serial"]
    if args.json:
        payload = {"devices": [d.as_dict() for d in listing.devices], "errors": listing.errors}
        print(json.dumps(payload, indent=2))
    else:
        print(_table(listing))
    return 0


def _table(listing: Listing) -> str:
    lines = []
    for d in listing.devices:
        ids = f"{d.vid:04x}:{d.pid:04x}" if d.vid is not None and d.pid is not None else "-"
        profile = d.profile or "(no profile)"
        lines.append(f"{d.kind:<6} {ids:<9} {profile:<20} {d.name[:32]:<32} {d.url}")
    if not lines:
        lines.append("no tracker devices found (use --all to list every device)")
    for kind, why in listing.errors.items():
        lines.append(f"{kind}: not listed: {why}")
    return "\n".join(lines)
