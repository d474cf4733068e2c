"""Sources chosen by URL, in the manner of pyserial's `serial_for_url`.

    hid://VID:PID[?serial=…&path=…&profile=…&rate=…]     (VID:PID in hex, not host:port)
    serial:///dev/ttyUSB0?baud=921600&protocol=cobs|text
    usb://VID:PID[?serial=…&profile=…]
    ws://…  or  ingest:[NAME][?queue=…]                   (the network-ingest source)
    replay://…                                            (registered by replay/, see below)

Options every scheme takes: `profile` (a profile name or .toml path; by default the profile whose
VID/PID matches), `transform` (identity|unity|zup), `roles` (e.g. `0:head,1:left_hand`),
`backoff` and `backoff_cap` (reconnect delays, seconds). URL options override the profile.

`open_source(url)` returns the source constructed but not yet opened (`await source.open()`).
Other packages add schemes with `register_scheme(name, factory, options=…)`; a factory is
``factory(url: SourceUrl, **inject) -> TrackerSource``; `inject` carries test doubles such as
`hid_module=` or `usb_backend=` through `open_source(url, **inject)`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, unquote

from drivers import factories
from drivers.base import TrackerSource
from drivers.urls import COMMON_OPTIONS, SourceUrl

Factory = Callable[..., TrackerSource]


@dataclass(frozen=True)
class _Scheme:
    factory: Factory
    options: tuple[str, ...]
    help: str


_SCHEMES: dict[str, _Scheme] = {}
# Modules outside drivers/ that register schemes; imported on first use (not at import time, since
# they import this module) so `open_source("replay://…")` works without a prior import.
_PLUGINS: tuple[str, ...] = ("replay.source",)
_plugins_loaded = False


def _load_plugins() -> None:
    global _plugins_loaded
    if not _plugins_loaded:
        _plugins_loaded = True
        for module in _PLUGINS:
            importlib.import_module(module)


def register_scheme(
    scheme: str, factory: Factory, *, options: Iterable[str] = (), help: str = ""
) -> None:
    """Add (or replace) a URL scheme; `options` are its query keys besides the common ones."""
    _SCHEMES[scheme.lower()] = _Scheme(factory, tuple(options), help)


def schemes() -> dict[str, str]:
    """Registered schemes and their one-line help."""
    _load_plugins()
    return {name: s.help for name, s in sorted(_SCHEMES.items())}


def parse_source_url(url: str) -> SourceUrl:
    """Split and check a source URL; ValueError names what is accepted."""
    _load_plugins()
    scheme, sep, rest = url.partition(":")
    scheme = scheme.lower()
    if not sep or scheme not in _SCHEMES:
        raise ValueError(
            f"unknown source URL {url!r}; accepted schemes: "
            f"{', '.join(f'{s}:' for s in sorted(_SCHEMES))}"
        )
    if rest.startswith("//"):
        rest = rest[2:]
    target, _, query = rest.partition("?")
    options: dict[str, str] = {}
    for key, value in parse_qsl(query, keep_blank_values=True):
        if key in options:
            raise ValueError(f"{url}: option {key!r} given twice")
        options[key] = value
    accepted = (*_SCHEMES[scheme].options, *COMMON_OPTIONS)
    for key in options:
        if key not in accepted:
            raise ValueError(
                f"{url}: unknown option {key!r} for {scheme}:; accepted: {', '.join(accepted)}"
            )
    return SourceUrl(url, scheme, unquote(target), options)


def open_source(url: str, **inject: Any) -> TrackerSource:
    """The source for `url`, constructed but not opened."""
    parsed = parse_source_url(url)
    return _SCHEMES[parsed.scheme].factory(parsed, **inject)


def _register_builtin() -> None:
    register_scheme(
        "hid",
        factories.hid_factory,
        options=factories.HID_OPTIONS,
        help="hid://VID:PID[?serial=…&path=…&rate=…] HID tracker (hidapi)",
    )
    register_scheme(
        "serial",
        factories.serial_factory,
        options=factories.SERIAL_OPTIONS,
        help="serial:///dev/ttyUSB0?baud=…&protocol=cobs|text",
    )
    register_scheme(
        "usb",
        factories.usb_factory,
        options=factories.USB_OPTIONS,
        help="usb://VID:PID[?serial=…] vendor-class USB tracker (pyusb)",
    )
    for name in ("ws", "wss", "ingest"):
        register_scheme(
            name,
            factories.ingest_factory,
            options=factories.INGEST_OPTIONS,
            help="network ingest: a headset app pushes poses to the service",
        )


_register_builtin()
