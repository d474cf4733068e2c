"""`replay://FILE?speed=…&loop=…&clock=recorded|live`: a recording as a tracker source.

- `clock=recorded` (default): samples keep their recorded host and device times and `inputs()`
  also yields the recorded assembler ticks, so re-assembling gives the recorded frames bit for bit.
  `speed=0` replays as fast as the consumer reads; otherwise inputs are paced at `speed`×.
- `clock=live`: samples are stamped with `time.monotonic_ns()` when yielded, paced at `speed`×
  (> 0), device times scaled by 1/speed; a consumer ticks the assembler itself, as for hardware.
- `loop=1` repeats forever; each pass is shifted by the recording's span plus one model frame,
  and sequence numbers continue across passes so the assembler sees one unbroken stream.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from drivers.assembler import Tick
from drivers.base import Role, SourceInfo, TrackerSample, TrackerSource
from drivers.registry import register_scheme
from drivers.urls import SourceUrl
from drivers.validate import SampleValidator, ValidatorConfig
from replay.passes import PassShifter, item_time, to_payload
from replay.reader import RecordingReader, iter_inputs

_ACCEPTED = "speed (≥ 0), loop (0/1), clock (recorded|live)"
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off"}


@dataclass(frozen=True)
class ReplayOptions:
    path: Path
    speed: float = 1.0
    loop: bool = False
    clock: str = "recorded"


def parse_replay_url(url: str) -> ReplayOptions:
    parts = urlsplit(url)
    if parts.scheme != "replay":
        raise ValueError(f"not a replay URL: {url!r} (expected replay:///abs/file.mcap)")
    raw_path = (parts.netloc + parts.path) if parts.netloc else parts.path
    if not raw_path:
        raise ValueError(f"replay URL {url!r} names no file")
    opts = ReplayOptions(Path(raw_path))
    for key, value in parse_qsl(parts.query, keep_blank_values=True):
        if key == "speed":
            try:
                speed = float(value)
            except ValueError:
                raise ValueError(f"replay speed must be a number, got {value!r}") from None
            if not speed >= 0:
                raise ValueError(f"replay speed must be ≥ 0, got {value!r}")
            opts = dataclasses.replace(opts, speed=speed)
        elif key == "loop":
            if value.lower() not in _TRUE | _FALSE:
                raise ValueError(f"replay loop must be 0 or 1, got {value!r}")
            opts = dataclasses.replace(opts, loop=value.lower() in _TRUE)
        elif key == "clock":
            if value not in ("recorded", "live"):
                raise ValueError(f"replay clock must be 'recorded' or 'live', got {value!r}")
            opts = dataclasses.replace(opts, clock=value)
        else:
            raise ValueError(f"unknown replay URL parameter {key!r}; accepted: {_ACCEPTED}")
    if opts.clock == "live" and opts.speed == 0:
        raise ValueError("replay clock=live needs a speed > 0")
    return opts


class ReplaySource(TrackerSource):
    """One stream per open: `inputs()` and iterating the source share the position in the file."""

    def __init__(self, url: str) -> None:
        self.options = parse_replay_url(url)
        super().__init__(SourceInfo(kind="replay", url=url, ids={"path": str(self.options.path)}))
        self._stream: AsyncIterator[TrackerSample | Tick] | None = None

    @property
    def clock(self) -> str:
        return self.options.clock

    async def _open(self) -> None:
        RecordingReader(self.options.path)  # FileNotFoundError naming the path
        # The checks every source applies (NaN, order, absurd times), on the unwrapped times.
        checks = ValidatorConfig(wrapping=False)
        self._validator = SampleValidator(
            self.status, role_map={int(r): r for r in Role}, config=checks
        )
        self._closed = asyncio.Event()
        self._own_seq: dict[Role, int] = {}
        self._stream = self._paced()
        self.status.connected = True

    async def _close(self) -> None:
        # Wakes a paced wait; the stream then ends, so pending reads get StopAsyncIteration.
        if self._stream is not None:
            self._closed.set()
            self._stream = None

    async def _samples(self) -> AsyncIterator[TrackerSample]:
        async for item in self.inputs():
            if isinstance(item, TrackerSample):
                yield item

    async def inputs(self) -> AsyncIterator[TrackerSample | Tick]:
        """Samples (and, on the recorded clock, ticks) in recorded order, paced by `speed`."""
        while (stream := self._stream) is not None:
            try:
                item = await anext(stream)
            except StopAsyncIteration:
                return
            yield item

    def _passes(self) -> Iterator[TrackerSample | Tick]:
        looper = PassShifter()
        while True:
            first = last = None
            for item in iter_inputs(self.options.path):
                t = item_time(item)
                first = t if first is None else first
                last = t
                yield looper.apply(item)
            if not self.options.loop or first is None or last is None:
                return
            looper.new_pass(last - first)

    async def _paced(self) -> AsyncIterator[TrackerSample | Tick]:
        live, speed = self.options.clock == "live", self.options.speed
        t0: int | None = None
        wall0 = time.monotonic_ns()
        for item in self._passes():
            if live and isinstance(item, Tick):
                continue
            t = item_time(item)
            t0 = t if t0 is None else t0
            delay = wall0 + int((t - t0) / speed) - time.monotonic_ns() if speed > 0 else 0
            if await self._closed_within(max(delay, 0) / 1e9):
                return
            if isinstance(item, TrackerSample):
                if live:
                    item = _restamp(item, speed)
                checked = self._check(item)
                if checked is None:
                    continue
                item = checked
            yield item

    async def _closed_within(self, seconds: float) -> bool:
        """Wait `seconds` (0: just yield to the loop); True as soon as the source is closed."""
        if seconds <= 0:
            await asyncio.sleep(0)
            return self._closed.is_set()
        try:
            await asyncio.wait_for(self._closed.wait(), seconds)
        except TimeoutError:
            return False
        return True

    def _check(self, s: TrackerSample) -> TrackerSample | None:
        """Count faults like a live source; pass good samples through bit for bit."""
        seq = s.seq
        if seq is None:  # a recording without seqs: number them, so order checks still work
            seq = self._own_seq[s.role] = self._own_seq.get(s.role, -1) + 1
        payload = to_payload(s, int(s.role), seq, wrap=False)
        checked = self._validator.accept(payload, s.t_host_ns)
        if checked is None:
            return None
        norm = float(np.linalg.norm(s.orientation))
        return s if abs(norm - 1.0) < 1e-6 else replace(s, orientation=checked.orientation)


def _restamp(s: TrackerSample, speed: float) -> TrackerSample:
    dev = s.t_device_us
    return replace(
        s, t_host_ns=time.monotonic_ns(), t_device_us=None if dev is None else int(dev / speed)
    )


def replay_factory(url: SourceUrl, **_inject: object) -> ReplaySource:
    return ReplaySource(url.raw)


register_scheme(
    "replay",
    replay_factory,
    options=("speed", "loop", "clock"),
    help="replay:///abs/file.mcap[?speed=1&loop=0&clock=recorded|live] a recorded session",
)
