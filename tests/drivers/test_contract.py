"""ONE contract suite, the same assertions for every source kind, each through its fake device.

Adding a source kind: add an entry to `RIGS` below (a name → zero-argument factory returning an
object with the `harness.Rig` interface: `name`, `faults`, `source`, `async open()`,
`async send(payloads)` (called once per test with everything to deliver), `async close()`).
E.g. the replay source adds `RIGS["replay"] = ReplayRig` where `send` writes the payloads to a
recording and starts the replay. Every test below then runs for it too.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable

import numpy as np
import pytest

from drivers.base import ErrorKind, Role
from tests.drivers.harness import RIG_FACTORIES, Rig, drain_until, eventually, pose, take
from tests.drivers.replay_rigs import REPLAY_RIGS

# Replay: the replay:// source, and recordings played through each fake device (real drivers).
RIGS: dict[str, Callable[[], Rig]] = {**RIG_FACTORIES, **REPLAY_RIGS}


@pytest.fixture(params=sorted(RIGS))
def rig_factory(request: pytest.FixtureRequest) -> Callable[[], Rig]:
    return RIGS[request.param]


def run(coro_fn: Callable[[Rig], object], factory: Callable[[], Rig]) -> None:
    async def main() -> None:
        rig = factory()
        await rig.open()
        try:
            await coro_fn(rig)  # type: ignore[misc]
        finally:
            await rig.close()

    asyncio.run(main())


WRAP = 2**32
T0 = WRAP - 25_000  # the device clock wraps during every test stream


def stream(n: int, sensor_cycle: int = 3, t0: int = T0, step_us: int = 5_000) -> list:
    """n valid payloads round-robin over sensors, seq per sensor, times crossing the u32 wrap."""
    out = []
    for i in range(n):
        sensor = i % sensor_cycle
        out.append(
            pose(
                seq=250 + i // sensor_cycle,
                t_us=t0 + i * step_us,
                sensor=sensor,
                position=(0.01 * i, 1.5, -0.02 * i),
                buttons=i % 4,
            )
        )
    return out


def test_delivers_every_valid_sample_in_order(rig_factory: Callable[[], Rig]) -> None:
    async def body(rig: Rig) -> None:
        payloads = stream(24)
        await rig.send(payloads)
        samples = await take(rig.source, len(payloads))
        assert rig.source.status.connected
        assert [s.role for s in samples] == [Role(p.sensor) for p in payloads]
        assert [s.seq for s in samples] == [p.seq for p in payloads]
        assert [s.t_device_us for s in samples] == [p.device_time_us for p in payloads]
        assert samples[-1].t_device_us > WRAP  # unwrapped, not restarted at 0
        assert [s.buttons for s in samples] == [p.buttons for p in payloads]
        for s, p in zip(samples, payloads, strict=True):
            np.testing.assert_allclose(s.position, p.position, atol=1e-6)
            np.testing.assert_allclose(s.orientation, p.orientation, atol=1e-6)
        hosts = [s.t_host_ns for s in samples]
        assert hosts == sorted(hosts)
        assert rig.source.status.samples == len(payloads)
        assert sum(rig.source.status.errors.values()) == 0

    run(body, rig_factory)


def _fault_case(kind: ErrorKind) -> tuple[list, list]:
    """(payloads with one fault of `kind` in the middle, the payloads expected out)."""
    good = stream(6, sensor_cycle=1)
    bad = {
        ErrorKind.NAN: pose(
            seq=good[2].seq, t_us=good[2].device_time_us, position=(math.nan, 0.0, 0.0)
        ),
        ErrorKind.SEQUENCE: good[2],  # an exact duplicate
        ErrorKind.TIMESTAMP: pose(seq=good[3].seq, t_us=good[2].device_time_us + 3_600_000_000),
        ErrorKind.UNKNOWN_SENSOR: pose(seq=0, t_us=good[2].device_time_us, sensor=9),
    }[kind]
    return [*good[:3], bad, *good[3:]], good


@pytest.mark.parametrize(
    "kind",
    sorted([ErrorKind.NAN, ErrorKind.SEQUENCE, ErrorKind.TIMESTAMP, ErrorKind.UNKNOWN_SENSOR]),
)
def test_bad_payload_is_counted_in_its_own_counter_and_skipped(
    rig_factory: Callable[[], Rig], kind: ErrorKind
) -> None:
    async def body(rig: Rig) -> None:
        if kind not in rig.faults:
            pytest.skip(f"{rig.name} cannot carry a {kind.value} fault")
        sent, expected = _fault_case(kind)
        await rig.send(sent)
        samples = await take(rig.source, len(expected))
        assert [s.seq for s in samples] == [p.seq for p in expected]
        errors = rig.source.status.errors
        assert errors[kind] == 1
        assert sum(errors.values()) == 1, {k.value: v for k, v in errors.items() if v}

    run(body, rig_factory)


def test_zero_quaternion_counts_as_nan_and_orientation_is_normalised(
    rig_factory: Callable[[], Rig],
) -> None:
    async def body(rig: Rig) -> None:
        sent = [
            pose(1, 1000, orientation=(0.0, 0.0, 0.0, 0.0)),
            pose(2, 2000, orientation=(0.0, 0.0, 0.0, 2.0)),
        ]
        await rig.send(sent)
        (sample,) = await take(rig.source, 1)
        np.testing.assert_allclose(sample.orientation, [0, 0, 0, 1], atol=1e-9)
        assert rig.source.status.errors[ErrorKind.NAN] == 1

    run(body, rig_factory)


def test_close_ends_iteration_and_disconnects(rig_factory: Callable[[], Rig]) -> None:
    async def main() -> None:
        rig = rig_factory()
        await rig.open()
        await rig.send(stream(3))
        got = await take(rig.source, 3)
        assert len(got) == 3
        it: AsyncIterator = aiter(rig.source)
        pending = asyncio.ensure_future(anext(it))
        await rig.close()
        assert not rig.source.status.connected
        with pytest.raises(StopAsyncIteration):
            async with asyncio.timeout(10):
                await pending

    asyncio.run(main())


def test_hot_plug_is_reported_and_delivery_resumes(rig_factory: Callable[[], Rig]) -> None:
    async def body(rig: Rig) -> None:
        unplug, replug = getattr(rig, "unplug", None), getattr(rig, "replug", None)
        if unplug is None or replug is None:
            pytest.skip(f"{rig.name} cannot be unplugged")
        status = rig.source.status
        await rig.send(stream(2))
        await take(rig.source, 2)
        reader = asyncio.ensure_future(take(rig.source, 3))
        unplug()
        await eventually(lambda: not status.connected)
        assert status.errors[ErrorKind.DISCONNECT] == 1 and status.reconnects == 0
        replug()
        await eventually(lambda: status.connected)
        # A replugged device may have rebooted: its clock and seqs restart.
        await rig.send([pose(i, 1_000 * (i + 1), sensor=i) for i in range(3)])
        assert [s.role for s in await reader] == [Role.HEAD, Role.LEFT_HAND, Role.RIGHT_HAND]
        assert status.reconnects == 1 and status.errors[ErrorKind.DISCONNECT] == 1
        assert sum(status.errors.values()) == 1

    run(body, rig_factory)


def test_info_names_kind_and_url(rig_factory: Callable[[], Rig]) -> None:
    async def body(rig: Rig) -> None:
        info = rig.source.info
        assert info.kind in {"hid", "serial", "usb", "ws", "replay"}
        assert info.url
        assert set(info.roles) >= {Role.HEAD, Role.LEFT_HAND, Role.RIGHT_HAND}
        await rig.send(stream(1))
        await drain_until(rig.source, lambda s: True)

    run(body, rig_factory)
