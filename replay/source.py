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
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, urlsplit

from drivers.assembler import Tick
from drivers.base import SourceInfo, TrackerSample, TrackerSource
from replay.reader import RecordingReader, iter_inputs

_ACCEPTED = "speed (≥ 0), loop (0/1), clock (recorded|live)"
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off"}
PASS_GAP_NS = 1_000_000_000 // 30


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


def _time(item: TrackerSample | Tick) -> int:
    return item.t_now_ns if isinstance(item, Tick) else item.t_host_ns


class _Looper:
    """Shifts times and continues sequence numbers across passes of the same recording."""

    def __init__(self) -> None:
        self.shift_ns = 0
        self._seq_out: dict[object, int] = {}  # (device, role) → last seq yielded
        self._seq_add: dict[object, int] = {}  # (device, role) → offset for this pass

    def new_pass(self, span_ns: int) -> None:
        self.shift_ns += span_ns + PASS_GAP_NS
        self._seq_add.clear()

    def apply(self, item: TrackerSample | Tick) -> TrackerSample | Tick:
        if isinstance(item, Tick):
            return Tick(item.t_now_ns + self.shift_ns)
        seq = item.seq
        if seq is not None:
            key = (item.device_id, item.role)
            if key not in self._seq_add:
                last = self._seq_out.get(key)
                self._seq_add[key] = 0 if last is None else (last + 1 - seq) % 256
            seq = (seq + self._seq_add[key]) % 256
            self._seq_out[key] = seq
        dev = item.t_device_us
        return dataclasses.replace(
            item,
            t_host_ns=item.t_host_ns + self.shift_ns,
            t_device_us=None if dev is None else dev + self.shift_ns // 1000,
            seq=seq,
        )


class ReplaySource(TrackerSource):
    def __init__(self, url: str) -> None:
        self.options = parse_replay_url(url)
        super().__init__(SourceInfo(kind="replay", url=url, ids={"path": str(self.options.path)}))
        self._open_flag = False

    @property
    def clock(self) -> str:
        return self.options.clock

    async def _open(self) -> None:
        RecordingReader(self.options.path)  # FileNotFoundError naming the path
        self._open_flag = True
        self.status.connected = True

    async def _close(self) -> None:
        self._open_flag = False

    async def _samples(self) -> AsyncIterator[TrackerSample]:
        async for item in self.inputs():
            if isinstance(item, TrackerSample):
                yield item

    def _passes(self) -> Iterator[TrackerSample | Tick]:
        looper = _Looper()
        while True:
            first = last = None
            for item in iter_inputs(self.options.path):
                t = _time(item)
                first = t if first is None else first
                last = t
                yield looper.apply(item)
            if not self.options.loop or first is None or last is None:
                return
            looper.new_pass(last - first)

    async def inputs(self) -> AsyncIterator[TrackerSample | Tick]:
        """Samples (and, on the recorded clock, ticks) in recorded order, paced by `speed`."""
        live, speed = self.options.clock == "live", self.options.speed
        t0: int | None = None
        wall0 = time.monotonic_ns()
        for item in self._passes():
            if not self._open_flag:
                return
            if live and isinstance(item, Tick):
                continue
            t = _time(item)
            t0 = t if t0 is None else t0
            if speed > 0:
                due = wall0 + int((t - t0) / speed)
                delay = due - time.monotonic_ns()
                if delay > 0:
                    await asyncio.sleep(delay / 1e9)
            else:
                await asyncio.sleep(0)  # stay cancellable and fair when unpaced
            if live and isinstance(item, TrackerSample):
                dev = item.t_device_us
                item = dataclasses.replace(
                    item,
                    t_host_ns=time.monotonic_ns(),
                    t_device_us=None if dev is None else int(dev / speed),
                )
            if isinstance(item, TrackerSample):
                self.status.count_sample(item.t_host_ns)
            yield item


def open_replay(url: str) -> ReplaySource:
    return ReplaySource(url)
