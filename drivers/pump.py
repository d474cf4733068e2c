"""The async driver of a `FrameAssembler`: source samples (and clock ticks) in, frames out.

Live sources get a tick every `tick_s` while they are silent, so frames keep coming (HELD, then
LOST) when a tracker stops. The ticks that emitted frames are recorded with the samples: they are
the assembler's only other input, so a recording re-assembles bit for bit. Recorded-clock replays
carry those ticks in their input stream and run with `tick_s=None`.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterable, AsyncIterator, Callable
from typing import Protocol

from drivers.assembler import AssembledFrame, FrameAssembler, Tick
from drivers.base import TrackerSample


class InputRecorder(Protocol):
    def write_sample(self, s: TrackerSample) -> None: ...
    def write_tick(self, t_now_ns: int) -> None: ...
    def write_frame(self, f: AssembledFrame) -> None: ...


async def pump(
    inputs: AsyncIterable[TrackerSample | Tick],
    assembler: FrameAssembler,
    on_frame: Callable[[AssembledFrame], None],
    *,
    recorder: InputRecorder | None = None,
    tick_s: float | None = 0.02,
    clock: Callable[[], int] = time.monotonic_ns,
) -> None:
    """Run until `inputs` ends (or the task is cancelled)."""
    it: AsyncIterator[TrackerSample | Tick] = aiter(inputs)
    pending: asyncio.Future[TrackerSample | Tick] | None = None
    try:
        while True:
            if pending is None:
                pending = asyncio.ensure_future(anext(it))
            done, _ = await asyncio.wait({pending}, timeout=tick_s)
            if pending in done:
                try:
                    item = pending.result()
                except StopAsyncIteration:
                    pending = None
                    return
                pending = None
            else:
                item = Tick(clock())
            _feed(assembler, item, on_frame, recorder)
    finally:
        if pending is not None:
            await _settle(pending, assembler, on_frame, recorder)


async def _settle(
    pending: asyncio.Future[TrackerSample | Tick],
    assembler: FrameAssembler,
    on_frame: Callable[[AssembledFrame], None],
    recorder: InputRecorder | None,
) -> None:
    """On a stop: a sample the source already handed over was read from the device, so it is fed
    (and recorded) like any other; a read still waiting is cancelled and waited for."""
    if pending.done():
        if not pending.cancelled() and pending.exception() is None:
            _feed(assembler, pending.result(), on_frame, recorder)
        return
    pending.cancel()
    with contextlib.suppress(asyncio.CancelledError, StopAsyncIteration):
        await pending


def _feed(
    assembler: FrameAssembler,
    item: TrackerSample | Tick,
    on_frame: Callable[[AssembledFrame], None],
    recorder: InputRecorder | None,
) -> None:
    if isinstance(item, TrackerSample) and recorder is not None:
        recorder.write_sample(item)
    frames = assembler.feed(item)
    if isinstance(item, Tick) and frames and recorder is not None:
        recorder.write_tick(item.t_now_ns)  # only ticks that emitted frames change anything
    for f in frames:
        if recorder is not None:
            recorder.write_frame(f)
        on_frame(f)
