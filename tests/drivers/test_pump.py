"""pump: samples and live ticks into the assembler; only frame-emitting ticks are recorded."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from drivers.assembler import NS_PER_S, AssembledFrame, FrameAssembler, RoleFlag, Tick
from drivers.base import TRACKED_ROLES, TrackerSample
from drivers.pump import pump
from replay.reader import read_recording
from replay.recorder import Recorder
from replay.schemas import SessionMeta

MS = 1_000_000


def test_silent_source_is_ticked_and_the_emitting_tick_recorded(tmp_path: Path) -> None:
    t0 = 30 * NS_PER_S // 30  # a grid point
    frames: list[AssembledFrame] = []
    done = asyncio.Event()

    def on_frame(f: AssembledFrame) -> None:
        frames.append(f)
        done.set()

    async def source() -> AsyncIterator[TrackerSample]:
        for r in TRACKED_ROLES:
            yield TrackerSample(r, t0 - MS, np.zeros(3), np.array([0.0, 0, 0, 1]))
        await done.wait()  # then silence: only the pump's ticks can emit the frame

    now = iter([t0 + 50 * MS, t0 + 120 * MS] + [t0 + 130 * MS] * 1000)
    with Recorder(tmp_path / "p.mcap", SessionMeta("t")) as rec:
        asyncio.run(
            pump(
                source(),
                FrameAssembler(),
                on_frame,
                recorder=rec,
                tick_s=0.001,
                clock=lambda: next(now),
            )
        )
    assert [f.index for f in frames] == [30]
    assert frames[0].role_flag(TRACKED_ROLES[0]) == RoleFlag.HELD
    got = read_recording(tmp_path / "p.mcap")
    # Three samples, then the tick at +120 ms that emitted the frame (the +50 ms one did nothing).
    assert [type(x) for x in got.inputs] == [TrackerSample] * 3 + [Tick]
    assert got.inputs[-1] == Tick(t0 + 120 * MS)
    assert len(got.frames) == 1


def test_a_sample_read_when_the_pump_is_stopped_is_still_recorded(tmp_path: Path) -> None:
    """A stop (the record command's --duration cancels the pump) can land after the source has
    handed over a sample and before the pump has fed it: that sample was read from the device,
    so it must reach the recording."""
    head = TrackerSample(TRACKED_ROLES[0], 10 * MS, np.zeros(3), np.array([0.0, 0, 0, 1]))
    left = TrackerSample(TRACKED_ROLES[1], 11 * MS, np.zeros(3), np.array([0.0, 0, 0, 1]))

    async def main() -> None:
        task: asyncio.Task[None] | None = None

        async def source() -> AsyncIterator[TrackerSample]:
            yield head
            assert task is not None
            task.cancel()  # the stop arrives while this sample is being handed over
            yield left
            await asyncio.Event().wait()

        with Recorder(tmp_path / "stop.mcap", SessionMeta("t")) as rec:
            task = asyncio.ensure_future(
                pump(source(), FrameAssembler(), lambda f: None, recorder=rec, tick_s=None)
            )
            with contextlib.suppress(asyncio.CancelledError):
                await task

    asyncio.run(main())
    got = read_recording(tmp_path / "stop.mcap")
    assert [s.t_host_ns for s in got.samples] == [10 * MS, 11 * MS]


def test_what_a_source_has_queued_is_fed_in_a_few_turns_of_the_loop() -> None:
    """A busy event loop gives each task one turn at a time: a pump that needs a turn per item
    falls behind a source that queues a socket's messages many at a time (the ingest queue then
    overflows). Everything queued is fed in a few turns."""
    items = 1000
    turns = 0
    fed: list[int] = []

    async def source() -> AsyncIterator[TrackerSample]:
        for k in range(items):  # all queued already: nothing to wait for
            yield TrackerSample(TRACKED_ROLES[k % 3], k * MS, np.zeros(3), np.array([0.0, 0, 0, 1]))

    async def other_task() -> None:
        nonlocal turns
        while True:
            turns += 1
            await asyncio.sleep(0)

    class Counting(FrameAssembler):
        def feed(self, item: TrackerSample | Tick) -> list[AssembledFrame]:
            if isinstance(item, TrackerSample):
                fed.append(item.t_host_ns)
            return super().feed(item)

    async def main() -> None:
        other = asyncio.create_task(other_task())
        await pump(source(), Counting(), lambda f: None, tick_s=0.02)
        other.cancel()

    asyncio.run(main())
    assert len(fed) == items
    assert turns <= items // 64 + 4  # one turn per 64 items, not one or two per item


def test_a_failure_while_ticking_ends_the_pump_with_that_error() -> None:
    t0 = 30 * NS_PER_S // 30

    def on_frame(f: AssembledFrame) -> None:
        raise RuntimeError("publishing broke")

    async def source() -> AsyncIterator[TrackerSample]:
        for r in TRACKED_ROLES:
            yield TrackerSample(r, t0 - MS, np.zeros(3), np.array([0.0, 0, 0, 1]))
        await asyncio.Event().wait()  # silence: only a tick can emit the frame

    now = iter([t0 + 120 * MS] * 1000)
    with pytest.raises(RuntimeError, match="publishing broke"):
        asyncio.run(
            pump(source(), FrameAssembler(), on_frame, tick_s=0.001, clock=lambda: next(now))
        )
