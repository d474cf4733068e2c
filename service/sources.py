"""`replay+hid:FILE?speed=1&loop=1&jitter_ms=0&drop=0&seed=0`: a recording played through a fake
HID tracker hub that the REAL HID driver reads (replay.player → replay.fake_hid → drivers.hid).

For QA and the demo: the whole device path runs (report parsing, validation, device clock,
reconnect), only the USB hardware is replaced. `device` exposes the fake hub so tests can unplug
and replug it. Registered on import with the driver URL registry.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

from drivers.base import SourceStatus, TrackerSample, TrackerSource
from drivers.hid import HidSource
from drivers.registry import register_scheme
from drivers.urls import SourceUrl, source_options
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.player import HidSink, Player, PlayerOptions

FAKE_VID, FAKE_PID = 0x1209, 0x0007  # the reference hub's ids (profile s2-reference-hid)
OPTIONS = ("speed", "loop", "jitter_ms", "drop", "seed")


class FakeHidReplaySource(TrackerSource):
    def __init__(self, url: SourceUrl) -> None:
        path = Path(url.target)
        if not url.target:
            raise ValueError(f"{url.raw}: name a recording, e.g. replay+hid:assets/demo.mcap")
        if not path.is_file():
            raise ValueError(f"{url.raw}: no recording {path}")
        loop = url.options.get("loop", "0")
        if loop not in ("0", "1"):
            raise ValueError(f"{url.raw}: loop must be 0 or 1")
        self.options = PlayerOptions(
            speed=url.float_option("speed", 1.0) or 1.0,
            loop=loop == "1",
            seed=url.int_option("seed", 0) or 0,
            jitter_ms=url.float_option("jitter_ms", 0.0) or 0.0,
            drop=url.float_option("drop", 0.0) or 0.0,
        )
        self.device = FakeHidDevice(FAKE_VID, FAKE_PID, serial="REPLAY")
        self._hid = HidSource(
            FAKE_VID,
            FAKE_PID,
            url=url.raw,
            options=source_options(url, None),
            hid_module=FakeHidApi([self.device]),
        )
        super().__init__(self._hid.info)
        self.player = Player(path, HidSink(self.device), self.options)

    @property
    def status(self) -> SourceStatus:
        return self._hid.status

    async def _open(self) -> None:
        await self._hid.open()
        self.player.start()

    async def _close(self) -> None:
        self.player.stop()
        await self._hid.close()

    async def _samples(self) -> AsyncIterator[TrackerSample]:
        async for s in self._hid:
            yield s


def _factory(url: SourceUrl) -> TrackerSource:
    return FakeHidReplaySource(url)


register_scheme(
    "replay+hid",
    _factory,
    options=OPTIONS,
    help="replay+hid:FILE.mcap?speed=&loop=&jitter_ms=: a recording through a fake HID hub",
)
