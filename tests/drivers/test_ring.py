"""RingBuffer: O(1) append, last-N contiguous zero-copy views, wrap-around order."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES
from drivers.ring import RingBuffer


def frame(k: int) -> AssembledFrame:
    pos = np.full((3, 3), float(k))
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    flags = np.array([k % 3, 0, 0], dtype=np.uint8)
    return AssembledFrame(k, k * 10, k * 10 - 1, k * 10 + 1, TRACKED_ROLES, pos, quat, flags)


@given(capacity=st.integers(1, 40), appended=st.integers(1, 130), data=st.data())
def test_last_n_is_newest_frames_in_order(capacity: int, appended: int, data) -> None:
    ring = RingBuffer(capacity)
    for k in range(appended):
        ring.append(frame(k))
    assert len(ring) == min(appended, capacity) and ring.total == appended
    n = data.draw(st.integers(1, len(ring)))
    win = ring.last(n)
    expected = list(range(appended - n, appended))
    assert win.index.tolist() == expected
    assert win.positions[:, 0, 0].tolist() == [float(k) for k in expected]
    assert win.t_capture_ns.tolist() == [k * 10 - 1 for k in expected]
    assert win.flags[:, 0].tolist() == [k % 3 for k in expected]


def test_window_is_a_read_only_view_not_a_copy() -> None:
    ring = RingBuffer(4)
    for k in range(6):
        ring.append(frame(k))
    win = ring.last(4)
    assert win.positions.base is not None and np.shares_memory(win.positions, ring._pos)
    assert win.positions.flags.c_contiguous
    with pytest.raises(ValueError):
        win.positions[0, 0, 0] = 1.0


def test_bad_requests_raise_clear_errors() -> None:
    ring = RingBuffer(3)
    with pytest.raises(ValueError, match="holds 0"):
        ring.last(1)
    with pytest.raises(ValueError, match="positive"):
        RingBuffer(0)
    bad = AssembledFrame(0, 0, 0, 0, TRACKED_ROLES[:1], np.zeros((1, 3)), np.zeros((1, 4)),
                         np.zeros(1, dtype=np.uint8))  # fmt: skip
    with pytest.raises(ValueError, match="roles"):
        ring.append(bad)
