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
from collections.abc import AsyncIterable, Callable
from typing import Protocol

from drivers.assembler import AssembledFrame, FrameAssembler, Tick
from drivers.base import TrackerSample


class InputRecorder(Protocol):
    def write_sample(self, s: TrackerSample) -> None: ...
    def write_tick(self, t_now_ns: int) -> None: ...
    def write_frame(self, f: AssembledFrame) -> None: ...


FAIR_ITEMS = 64  # items fed in a row before the pump lets other tasks run


async def pump(
    inputs: AsyncIterable[TrackerSample | Tick],
    assembler: FrameAssembler,
    on_frame: Callable[[AssembledFrame], None],
    *,
    recorder: InputRecorder | None = None,
    tick_s: float | None = 0.02,
    clock: Callable[[], int] = time.monotonic_ns,
) -> None:
    """Run until `inputs` ends (or the task is cancelled).

    Items are read in this task, so everything a source has queued is fed in one turn of the
    event loop (a task per item would feed one per turn, and a busy loop would fall behind a
    source that queues a socket's messages many at a time); the ticks come from a task beside it.
    An item the source has handed over is always fed, even when a stop lands in between."""
    last = [time.monotonic()]  # when the last item was fed: the ticks measure silence from it
    ticker = None
    failed: list[BaseException] = []
    if tick_s is not None:
        ticker = asyncio.create_task(_tick(tick_s, last, assembler, on_frame, recorder, clock))
        ticker.add_done_callback(_raise_in(asyncio.current_task(), failed))
    try:
        fed = 0
        async for item in inputs:
            last[0] = time.monotonic()
            _feed(assembler, item, on_frame, recorder)
            fed += 1
            if fed % FAIR_ITEMS == 0:
                await asyncio.sleep(0)
    except asyncio.CancelledError:
        if failed:  # what a tick's frame raised ends the pump as if raised here
            raise failed[0] from None
        raise
    finally:
        if ticker is not None:
            ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ticker


def _raise_in(
    task: asyncio.Task[object] | None, failed: list[BaseException]
) -> Callable[[asyncio.Task[None]], None]:
    def done(ticker: asyncio.Task[None]) -> None:
        if not ticker.cancelled() and ticker.exception() is not None and task is not None:
            failed.append(ticker.exception())  # type: ignore[arg-type]
            task.cancel()

    return done


async def _tick(
    tick_s: float,
    last: list[float],
    assembler: FrameAssembler,
    on_frame: Callable[[AssembledFrame], None],
    recorder: InputRecorder | None,
    clock: Callable[[], int],
) -> None:
    """A tick each `tick_s` of silence, so frames keep coming (HELD, then LOST)."""
    while True:
        silent = time.monotonic() - last[0]
        if silent >= tick_s:
            _feed(assembler, Tick(clock()), on_frame, recorder)
            last[0], silent = time.monotonic(), 0.0
        await asyncio.sleep(tick_s - silent)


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
