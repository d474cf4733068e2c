"""`replay+hid:FILE?speed=1&loop=1&jitter_ms=0&drop=0&seed=0`: a recording played through a fake
HID tracker hub that the REAL HID driver reads (replay.player → replay.fake_hid → drivers.hid).

For QA and the demo: the whole device path runs (report parsing, validation, device clock,
reconnect), only the USB hardware is replaced. `device` exposes the fake hub so tests can unplug
and replug it. Registered on import with the driver URL registry.

A recording played once is finite: once the player has sent its last report and the driver has
read every one, the stream ends (a session then goes `ended`), as a `replay://` source does. It
ends `END_LINGER_S` later, as a device would still be read for a moment: long enough for the
assembler's wait on a silent tracker (`hold_ms`, 100 ms) to expire, so the last grid points are
emitted, and shorter than the loss timeout (`lost_ms`, 500 ms). A real hub never ends, so this
lives here, not in the HID driver.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

from drivers.base import SourceStatus, TrackerSample, TrackerSource
from drivers.hid import HidSource
from drivers.registry import register_scheme
from drivers.urls import SourceUrl, source_options
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.player import HidSink, Player, PlayerOptions

FAKE_VID, FAKE_PID = 0x1209, 0x0007  # the reference hub's ids (profile s2-reference-hid)
END_LINGER_S = 0.25
OPTIONS = ("speed", "loop", "jitter_ms", "drop", "seed")


class _PlayedOut(Exception):
    """Raised by a read once the recording is played and read: ends the driver's stream."""


class _FiniteHidSource(HidSource):
    """The real HID driver, whose read timeout ends the stream once `played_out()` holds."""

    def __init__(self, *args: Any, played_out: Callable[[], bool], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._played_out = played_out

    def _read(self) -> bytes | None:
        data = super()._read()
        if data is None and self._played_out():
            raise _PlayedOut
        return data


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
        self._hid = _FiniteHidSource(
            FAKE_VID,
            FAKE_PID,
            url=url.raw,
            options=source_options(url, None),
            hid_module=FakeHidApi([self.device]),
            played_out=self._played_out,
        )
        super().__init__(self._hid.info)
        self.player = Player(path, HidSink(self.device), self.options)
        self._drained_at: float | None = None  # when every report was first seen read

    @property
    def status(self) -> SourceStatus:
        return self._hid.status

    async def _open(self) -> None:
        await self._hid.open()
        self.player.start()

    async def _close(self) -> None:
        self.player.stop()
        await self._hid.close()

    def _played_out(self) -> bool:
        """Called by the driver's reader thread on each read timeout."""
        # The player first: once it is done nothing more is pushed, so an empty queue then means
        # every report was read (reads are serial; the last one's samples are already yielded).
        if self.options.loop or not self.player.finished or self.device.pending():
            return False
        now = time.monotonic()
        if self._drained_at is None:
            self._drained_at = now
        return now - self._drained_at >= END_LINGER_S

    async def _samples(self) -> AsyncIterator[TrackerSample]:
        try:
            async for s in self._hid:
                yield s
        except _PlayedOut:
            return


def _factory(url: SourceUrl) -> TrackerSource:
    return FakeHidReplaySource(url)


register_scheme(
    "replay+hid",
    _factory,
    options=OPTIONS,
    help="replay+hid:FILE.mcap?speed=&loop=&jitter_ms=: a recording through a fake HID hub",
)
