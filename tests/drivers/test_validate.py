"""The shared payload checks: order with seq wrap, gaps, late packets, clock restarts, logging."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from drivers.base import ErrorKind, Role, SourceStatus
from drivers.transforms import SourceTransform
from drivers.validate import RateLimitedLog, SampleValidator, ValidatorConfig
from tests.drivers.harness import pose

MS = 1_000_000  # ns


def feed(v: SampleValidator, payloads: list, host_step_ns: int = MS) -> list[int | None]:
    """Seqs of accepted samples, None for rejected ones."""
    out = []
    for i, p in enumerate(payloads):
        s = v.accept(p, t_host_ns=(i + 1) * host_step_ns)
        out.append(None if s is None else s.seq)
    return out


def test_seq_wraps_modulo_256() -> None:
    v = SampleValidator(SourceStatus())
    seqs = [254, 255, 0, 1]
    assert feed(v, [pose(s, 1000 * (i + 1)) for i, s in enumerate(seqs)]) == seqs
    assert sum(v.status.errors.values()) == 0


def test_late_packet_is_a_sequence_fault_not_a_timestamp_fault() -> None:
    v = SampleValidator(SourceStatus())
    got = feed(v, [pose(1, 10_000), pose(3, 30_000), pose(2, 20_000), pose(4, 40_000)])
    assert got == [1, 3, None, 4]
    assert v.status.errors[ErrorKind.SEQUENCE] == 1
    assert v.status.errors[ErrorKind.TIMESTAMP] == 0


def test_after_a_long_gap_device_time_decides_order() -> None:
    """200 packets lost at 1 kHz lap the 8-bit seq; the newer device time still wins."""
    v = SampleValidator(SourceStatus())
    got = feed(v, [pose(10, 1_000_000), pose(10 + 200, 1_200_000)], host_step_ns=200 * MS)
    assert got == [10, 210 % 256]


def test_forward_jump_allowed_up_to_host_elapsed_time() -> None:
    v = SampleValidator(SourceStatus(), config=ValidatorConfig(max_forward_us=100_000))
    assert v.accept(pose(1, 0), t_host_ns=0) is not None
    # 5 s later on the host, 5 s later on the device: a pause, not an absurd jump.
    assert v.accept(pose(2, 5_000_000), t_host_ns=5_000 * MS) is not None
    # 1 ms later on the host but 1 s on the device: absurd.
    assert v.accept(pose(3, 6_000_000), t_host_ns=5_001 * MS) is None
    assert v.status.errors[ErrorKind.TIMESTAMP] == 1


def test_device_clock_restart_reanchors_after_consistent_evidence() -> None:
    cfg = ValidatorConfig(reanchor_after=3)
    v = SampleValidator(SourceStatus(), config=cfg)
    before = [pose(i, 3_600_000_000 + i * 1000) for i in range(3)]
    after = [pose(i, 5_000 + i * 1000) for i in range(6)]  # rebooted: clock and seq from 0
    got = feed(v, before + after)
    assert got == [0, 1, 2, None, None, None, 3, 4, 5]
    assert v.status.errors[ErrorKind.TIMESTAMP] == 3


def test_sensors_are_independent_and_roles_come_from_the_map() -> None:
    v = SampleValidator(SourceStatus(), role_map={5: Role.RIGHT_HAND, 6: Role.HEAD})
    a = v.accept(pose(1, 100, sensor=5), 1)
    b = v.accept(pose(1, 100, sensor=6), 2)  # same seq and time, other sensor: fine
    assert a is not None and b is not None
    assert (a.role, b.role) == (Role.RIGHT_HAND, Role.HEAD)
    assert v.accept(pose(2, 200, sensor=0), 3) is None
    assert v.status.errors[ErrorKind.UNKNOWN_SENSOR] == 1


def test_transform_is_applied() -> None:
    v = SampleValidator(SourceStatus(), transform=SourceTransform("unity"))
    s = v.accept(pose(1, 1, position=(1.0, 2.0, 3.0)), 1)
    assert s is not None
    np.testing.assert_allclose(s.position, [1, 2, -3])


def test_fault_logging_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    log = RateLimitedLog(logging.getLogger("t"), per_second=3)
    with caplog.at_level(logging.WARNING, logger="t"):
        shown = [log.warning("crc", f"bad {i}", now_ns=i * MS) for i in range(100)]
        other = log.warning("nan", "x", now_ns=100 * MS)
        later = log.warning("crc", "again", now_ns=1_500 * MS)
    assert shown.count(True) == 3 and other and later
    assert "97 more faults suppressed" in caplog.text
    assert len(caplog.records) == 3 + 1 + 2
