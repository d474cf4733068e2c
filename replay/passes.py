"""Shared by the replay source and the player: loop passes and sample → wire payload."""

from __future__ import annotations

import dataclasses

from drivers.assembler import Tick
from drivers.base import TrackerSample
from drivers.protocol import U32_MOD, PosePayload

PASS_GAP_NS = 1_000_000_000 // 30  # one model frame between the end of a pass and the next


def item_time(item: TrackerSample | Tick) -> int:
    return item.t_now_ns if isinstance(item, Tick) else item.t_host_ns


class PassShifter:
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


def to_payload(s: TrackerSample, sensor: int, seq: int, *, wrap: bool = True) -> PosePayload:
    """The pose payload a tracker sends for `s` (device time from the receive time if absent)."""
    dev = s.t_device_us if s.t_device_us is not None else s.t_host_ns // 1000
    px, py, pz = (float(v) for v in s.position)
    qx, qy, qz, qw = (float(v) for v in s.orientation)
    return PosePayload(
        dev % U32_MOD if wrap else dev,
        seq % 256,
        sensor,
        s.flags & 0xFFFF,
        (px, py, pz),
        (qx, qy, qz, qw),
        s.buttons,
    )
