"""Player: deterministic payloads, pacing, loops, and the live path through a real driver."""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

import numpy as np
import pytest
from replay_streams import session_stream

from drivers.assembler import AssembledFrame, FrameAssembler, RoleFlag
from drivers.base import TrackerSample
from drivers.protocol import U32_MOD, PosePayload, seq_delta
from drivers.pump import pump
from drivers.registry import open_source
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.fake_serial import PtyPair
from replay.player import HidSink, Player, PlayerOptions, SerialSink
from replay.reader import read_recording
from replay.recorder import Recorder
from replay.schemas import SessionMeta


class Collect:
    def __init__(self) -> None:
        self.got: list[PosePayload] = []

    def send(self, payload: PosePayload) -> None:
        self.got.append(payload)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("player") / "walk.mcap"
    with Recorder(path, SessionMeta("t"), foxglove=False) as rec:
        for item in session_stream(1.0, seed=7):
            assert isinstance(item, TrackerSample)
            rec.write_sample(item)
    return path


def samples_of(path: Path) -> list[TrackerSample]:
    return read_recording(path).samples


def test_payloads_mirror_the_recorded_samples(recording: Path) -> None:
    sink = Collect()
    Player(recording, sink, PlayerOptions(speed=0)).run()
    rec = samples_of(recording)
    assert len(sink.got) == len(rec)
    for p, s in zip(sink.got, rec, strict=True):
        assert (p.sensor, p.seq, p.device_time_us) == (int(s.role), s.seq, s.t_device_us)
        assert p.position == tuple(float(v) for v in s.position)


def test_fixed_seed_is_deterministic_and_seeds_differ(recording: Path) -> None:
    opts = PlayerOptions(speed=2.0, seed=11, jitter_ms=3.0, drop=0.1)
    a = list(Player(recording, Collect(), opts).payloads())
    b = list(Player(recording, Collect(), opts).payloads())
    c = list(
        Player(
            recording, Collect(), PlayerOptions(2.0, seed=12, jitter_ms=3.0, drop=0.1)
        ).payloads()
    )
    assert a == b
    assert a != c
    assert 0 < len(a) < len(samples_of(recording))


def test_speed_scales_the_schedule(recording: Path) -> None:
    one = list(Player(recording, Collect(), PlayerOptions(speed=1.0)).payloads())
    four = list(Player(recording, Collect(), PlayerOptions(speed=4.0)).payloads())
    assert [p for _, p in one] == [p for _, p in four]
    rec = samples_of(recording)
    span = rec[-1].t_host_ns - rec[0].t_host_ns
    assert one[-1][0] == span and four[-1][0] == span // 4


def test_loop_keeps_device_time_and_seq_running(recording: Path) -> None:
    player = Player(recording, Collect(), PlayerOptions(speed=0, loop=True))
    n = len(samples_of(recording))
    got = []
    for _, p in player.payloads():
        got.append(p)
        if len(got) == 3 * n:
            break
    by_sensor: dict[int, list[PosePayload]] = {}
    for p in got:
        by_sensor.setdefault(p.sensor, []).append(p)
    for seq in by_sensor.values():
        assert all(seq_delta(b.seq, a.seq) > 0 for a, b in itertools.pairwise(seq))
        times = [
            (b.device_time_us - a.device_time_us) % U32_MOD for a, b in itertools.pairwise(seq)
        ]
        assert max(times) < 200_000  # never backwards (that would be ~2³²)
    assert player.passes == 2


def test_bad_options_and_missing_files(tmp_path: Path, recording: Path) -> None:
    with pytest.raises(ValueError, match="drop"):
        PlayerOptions(drop=1.5)
    with pytest.raises(FileNotFoundError, match=r"gone\.mcap"):
        Player(tmp_path / "gone.mcap", Collect())
    with PtyPair() as pair, pytest.raises(ValueError, match="cobs, text"):
        SerialSink(pair, "morse")


def test_live_path_through_the_real_hid_driver(recording: Path) -> None:
    """Recording → Player (paced, 1×) → fake hidapi → HidSource → assembler on the live clock.

    The recorded motion is x = sin(t), z = t (t = device seconds), so each live frame can be
    checked on its own: interpolation on the live clock must reproduce the same curve."""
    device = FakeHidDevice(0x1209, 0x0001)
    source = open_source("hid://1209:0001", hid_module=FakeHidApi([device]))
    n = len(samples_of(recording))
    frames: list[AssembledFrame] = []

    async def run() -> None:
        async with source:
            player = Player(recording, HidSink(device), PlayerOptions(speed=1.0)).start()

            async def samples():
                count = 0
                async for s in source:
                    yield s
                    count += 1
                    if count == n:
                        return

            await pump(samples(), FrameAssembler(), frames.append, tick_s=0.05)
            player.join(5)

    asyncio.run(run())
    assert source.status.samples == n and sum(source.status.errors.values()) == 0
    ok = [f for f in frames if not f.flags.any()]
    assert len(ok) >= 25
    for f in ok:
        t = f.positions[:, 2]
        np.testing.assert_allclose(f.positions[:, 0], np.sin(t), atol=2e-4)
    steps = np.diff([f.positions[0, 2] for f in ok])
    assert abs(float(np.median(steps)) - 1 / 30) < 2e-3
    assert all(f.role_flag(r) == RoleFlag.OK for f in ok for r in f.roles)
