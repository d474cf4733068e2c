"""replay:// source: URL options, recorded-clock re-assembly bit for bit, loops, live clock."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
from replay_streams import session_stream

from drivers.assembler import AssembledFrame, FrameAssembler, Tick
from drivers.base import TrackerSample
from drivers.pump import pump
from replay.reader import read_recording
from replay.recorder import Recorder
from replay.schemas import SessionMeta
from replay.source import ReplaySource, parse_replay_url


async def _items(items: list[TrackerSample | Tick]) -> AsyncIterator[TrackerSample | Tick]:
    for it in items:
        yield it
        await asyncio.sleep(0)


def record_live_session(path: Path) -> list[AssembledFrame]:
    """A session with a 0.4 s silence of every tracker, during which only clock ticks emit."""
    items = session_stream(2.0, gap=(0.8, 1.2), seed=4)
    frames: list[AssembledFrame] = []
    with Recorder(path, SessionMeta("t")) as rec:
        asyncio.run(pump(_items(items), FrameAssembler(), frames.append, recorder=rec, tick_s=None))
    return frames


def replay_frames(url: str) -> list[AssembledFrame]:
    async def run() -> list[AssembledFrame]:
        src = ReplaySource(url)
        frames: list[AssembledFrame] = []
        async with src:
            await pump(src.inputs(), FrameAssembler(), frames.append, tick_s=None)
        return frames

    return asyncio.run(run())


def assert_same_frames(a: list[AssembledFrame], b: list[AssembledFrame]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.index, x.t_grid_ns, x.t_capture_ns, x.t_assembled_ns, x.roles) == (
            y.index,
            y.t_grid_ns,
            y.t_capture_ns,
            y.t_assembled_ns,
            y.roles,
        )
        assert x.positions.tobytes() == y.positions.tobytes()
        assert x.orientations.tobytes() == y.orientations.tobytes()
        assert x.flags.tobytes() == y.flags.tobytes()


def test_recorded_clock_reassembles_the_same_frames_bit_for_bit(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    live = record_live_session(path)
    held_or_lost = [f for f in live if f.flags.any()]
    ticks = [x for x in read_recording(path).inputs if isinstance(x, Tick)]
    assert len(live) > 50 and held_or_lost and ticks  # the gap really exercised hold and ticks
    replayed = replay_frames(f"replay://{path}?speed=0")  # from raw samples + ticks only
    assert_same_frames(replayed, live)
    assert_same_frames(read_recording(path).frames, live)  # and the recorded frames agree


def test_loop_continues_time_and_sequence(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    once = record_live_session(path)
    n_inputs = len(read_recording(path).inputs)

    async def run() -> tuple[
        list[TrackerSample | Tick], FrameAssembler, list[AssembledFrame], dict
    ]:
        src, asm, got, frames = (
            ReplaySource(f"replay:{path}?speed=0&loop=1"),
            FrameAssembler(),
            [],
            [],
        )
        async with src:
            async for item in src.inputs():
                got.append(item)
                frames += asm.feed(item)
                if len(got) == int(2.5 * n_inputs):
                    break
        return got, asm, frames, src.status.errors

    got, asm, frames, src_errors = asyncio.run(run())
    times = [x.t_now_ns if isinstance(x, Tick) else x.t_host_ns for x in got]
    assert times == sorted(times)
    # The passes join: no sample is a duplicate or out of order for the source or the assembler.
    assert sum(src_errors.values()) == 0
    assert asm.stats.duplicate == asm.stats.out_of_order == 0
    assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + len(frames)))
    assert len(frames) > 2 * len(once)


def test_live_clock_restamps_and_paces(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    record_live_session(path)
    recorded = read_recording(path).samples
    span = recorded[-1].t_host_ns - recorded[0].t_host_ns

    async def run() -> tuple[list[TrackerSample], int, int]:
        src = ReplaySource(f"replay://{path}?clock=live&speed=40")
        out: list[TrackerSample] = []
        async with src:
            t0 = time.monotonic_ns()
            async for s in src:
                out.append(s)
            t1 = time.monotonic_ns()
        return out, t0, t1

    got, t0, t1 = asyncio.run(run())
    assert len(got) == len(recorded)
    assert all(t0 <= s.t_host_ns <= t1 for s in got)
    assert [s.t_host_ns for s in got] == sorted(s.t_host_ns for s in got)
    assert t1 - t0 >= span / 40  # paced: never faster than the recording at 40×
    assert got[-1].t_device_us == int(recorded[-1].t_device_us / 40)  # type: ignore[operator]
    np.testing.assert_array_equal(got[5].position, recorded[5].position)


@pytest.mark.parametrize(
    ("url", "path", "speed", "loop", "clock"),
    [
        ("replay:///abs/x.mcap", "/abs/x.mcap", 1.0, False, "recorded"),
        ("replay:rel/x.mcap?speed=2.5&loop=1", "rel/x.mcap", 2.5, True, "recorded"),
        ("replay://rel/x.mcap?clock=live&loop=false", "rel/x.mcap", 1.0, False, "live"),
    ],
)
def test_url_options(url: str, path: str, speed: float, loop: bool, clock: str) -> None:
    o = parse_replay_url(url)
    assert (str(o.path), o.speed, o.loop, o.clock) == (path, speed, loop, clock)


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("replay:x.mcap?speed=fast", "speed must be a number"),
        ("replay:x.mcap?speed=-1", "≥ 0"),
        ("replay:x.mcap?loop=maybe", "loop must be 0 or 1"),
        ("replay:x.mcap?clock=wall", "'recorded' or 'live'"),
        ("replay:x.mcap?rate=3", "accepted: speed"),
        ("replay:x.mcap?clock=live&speed=0", "speed > 0"),
        ("replay:", "names no file"),
        ("hid://x", "not a replay URL"),
    ],
)
def test_bad_urls_name_what_is_accepted(url: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_replay_url(url)


def test_missing_file_fails_on_open(tmp_path: Path) -> None:
    src = ReplaySource(f"replay://{tmp_path}/nope.mcap")
    with pytest.raises(FileNotFoundError, match=r"nope\.mcap"):
        asyncio.run(src.open())


def test_samples_without_seq_or_device_time_replay_in_full(tmp_path: Path) -> None:
    path = tmp_path / "bare.mcap"
    items = [x for x in session_stream(0.5) if isinstance(x, TrackerSample)]
    bare = [dataclasses.replace(s, seq=None, t_device_us=None) for s in items]
    with Recorder(path, SessionMeta("t")) as rec:
        for s in bare:
            rec.write_sample(s)

    async def run() -> list[TrackerSample]:
        src = ReplaySource(f"replay://{path}?speed=0")
        async with src:
            return [s async for s in src]

    got = asyncio.run(run())
    assert [s.t_host_ns for s in got] == [s.t_host_ns for s in bare]
    assert all(s.seq is None for s in got)
