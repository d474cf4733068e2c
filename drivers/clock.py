"""Device clocks: unwrapping the u32 µs counter and mapping device time onto the host clock.

`DeviceTimeUnwrapper` turns the wrapping counter into a monotonic-ish 64-bit count; a late packet
from before a wrap maps to before it (negative step), not 71 minutes ahead.
`ClockOffsetEstimator` keeps a windowed MINIMUM of ``host − device``: transport delay is never
negative, so the smallest recent difference is the least-delayed packet and jitter or late packets
only ever raise the difference, never lower it. The window (host time) lets it follow drift.
"""

from __future__ import annotations

from collections import deque

from drivers.protocol import U32_MOD

_HALF_WRAP = U32_MOD // 2


class DeviceTimeUnwrapper:
    """u32 microsecond counter → unwrapped int microseconds (first sample = its raw value)."""

    def __init__(self) -> None:
        self._latest: int | None = None  # newest unwrapped time seen

    @property
    def latest_us(self) -> int | None:
        return self._latest

    def peek(self, raw_us: int) -> int:
        """The unwrapped value of `raw_us` relative to the newest time, without updating."""
        if self._latest is None:
            return raw_us % U32_MOD
        step = (raw_us - self._latest) % U32_MOD
        if step >= _HALF_WRAP:
            step -= U32_MOD  # older than the newest (late packet), possibly across a wrap
        return self._latest + step

    def unwrap(self, raw_us: int) -> int:
        value = self.peek(raw_us)
        if self._latest is None or value > self._latest:
            self._latest = value
        return value

    def reset(self) -> None:
        self._latest = None


class ClockOffsetEstimator:
    """Online estimate of ``offset = host_ns − device_ns`` as the windowed minimum."""

    def __init__(self, window_ns: int = 10_000_000_000) -> None:
        if window_ns <= 0:
            raise ValueError(f"clock window must be positive, got {window_ns} ns")
        self._window = window_ns
        # Monotonic deque of (host_ns, offset_ns): offsets strictly increasing, front = minimum.
        self._q: deque[tuple[int, int]] = deque()
        self.updates = 0

    @property
    def ready(self) -> bool:
        return bool(self._q)

    @property
    def offset_ns(self) -> int:
        if not self._q:
            raise ValueError("clock offset estimator has no samples yet")
        return self._q[0][1]

    def update(self, device_us: int, host_ns: int) -> int:
        """Add one (device, host) pair; returns the current offset estimate."""
        offset = host_ns - device_us * 1000
        q = self._q
        while q and q[-1][1] >= offset:
            q.pop()
        q.append((host_ns, offset))
        while q[0][0] < host_ns - self._window:
            q.popleft()
        self.updates += 1
        return q[0][1]

    def to_host_ns(self, device_us: int) -> int:
        """Device time mapped onto the host clock (the least-delayed reception of it)."""
        return device_us * 1000 + self.offset_ns

    def reset(self) -> None:
        self._q.clear()
        self.updates = 0
