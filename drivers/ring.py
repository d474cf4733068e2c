"""`RingBuffer`: the per-session store of assembled frames that the model worker reads windows from.

Fixed-capacity numpy arrays, O(1) append, and a zero-copy view of the last N frames. Every frame is
written twice, at `i` and `i + capacity` of arrays twice the capacity long, so the newest `n` frames
are always one contiguous slice: reading a window never copies or wraps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.assembler import AssembledFrame


@dataclass(frozen=True)
class FrameWindow:
    """Read-only views of the last `n` frames, oldest first (valid until `n` more appends)."""

    positions: np.ndarray  # (n, roles, 3) metres
    orientations: np.ndarray  # (n, roles, 4) quaternions (x, y, z, w)
    flags: np.ndarray  # (n, roles) RoleFlag bits
    valid: np.ndarray  # (n,) bool
    t_grid_ns: np.ndarray  # (n,) int64
    t_capture_ns: np.ndarray  # (n,) int64
    index: np.ndarray  # (n,) int64 grid index

    def __len__(self) -> int:
        return int(self.valid.shape[0])


class RingBuffer:
    """Holds the newest `capacity` frames of `roles` trackers."""

    def __init__(
        self, capacity: int, roles: int = 3, dtype: type[np.floating] = np.float32
    ) -> None:
        if capacity <= 0:
            raise ValueError(f"ring capacity must be positive, got {capacity}")
        self.capacity = capacity
        self.roles = roles
        size = 2 * capacity
        self._pos: np.ndarray = np.zeros((size, roles, 3), dtype=dtype)
        self._quat: np.ndarray = np.zeros((size, roles, 4), dtype=dtype)
        self._quat[..., 3] = 1.0
        self._flags = np.zeros((size, roles), dtype=np.uint8)
        self._valid = np.zeros(size, dtype=bool)
        self._t_grid = np.zeros(size, dtype=np.int64)
        self._t_capture = np.zeros(size, dtype=np.int64)
        self._index = np.zeros(size, dtype=np.int64)
        self._head = 0  # slot the next frame goes to, in [0, capacity)
        self.total = 0  # frames ever appended

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    @property
    def fill(self) -> float:
        return len(self) / self.capacity

    def append(self, frame: AssembledFrame) -> None:
        if frame.positions.shape != (self.roles, 3):
            raise ValueError(f"frame has {frame.positions.shape[0]} roles, ring holds {self.roles}")
        for slot in (self._head, self._head + self.capacity):
            self._pos[slot] = frame.positions
            self._quat[slot] = frame.orientations
            self._flags[slot] = frame.flags
            self._valid[slot] = frame.valid
            self._t_grid[slot] = frame.t_grid_ns
            self._t_capture[slot] = frame.t_capture_ns
            self._index[slot] = frame.index
        self._head = (self._head + 1) % self.capacity
        self.total += 1

    def last(self, n: int) -> FrameWindow:
        """The newest `n` frames (n ≤ len(self)) as views into the buffer, oldest first."""
        if not 0 < n <= len(self):
            raise ValueError(f"asked for the last {n} frames, the ring holds {len(self)}")
        # Slots head .. head+capacity-1 hold the newest `capacity` frames in order.
        end = self._head + self.capacity
        sl = slice(end - n, end)
        return FrameWindow(
            positions=_ro(self._pos[sl]),
            orientations=_ro(self._quat[sl]),
            flags=_ro(self._flags[sl]),
            valid=_ro(self._valid[sl]),
            t_grid_ns=_ro(self._t_grid[sl]),
            t_capture_ns=_ro(self._t_capture[sl]),
            index=_ro(self._index[sl]),
        )


def _ro(view: np.ndarray) -> np.ndarray:
    view = view.view()
    view.flags.writeable = False
    return view
