"""Synthetic tracker streams shared by the replay tests."""

from __future__ import annotations

import math

import numpy as np

from drivers.assembler import Tick
from drivers.base import TRACKED_ROLES, TrackerSample

NS = 1_000_000_000
MS = 1_000_000


def session_stream(
    seconds: float = 2.0, rate: int = 90, seed: int = 0, gap: tuple[float, float] | None = None
) -> list[TrackerSample | Tick]:
    """What a source delivers: three roles at `rate` Hz with receive jitter and random drops;
    during `gap` (seconds) every tracker is silent and only clock ticks arrive."""
    rng = np.random.default_rng(seed)
    out: list[TrackerSample | Tick] = []
    period_us = 1_000_000 // rate
    t_host = 0
    for i in range(int(seconds * rate)):
        t_dev = 50_000 + i * period_us
        t_s = t_dev / 1e6
        in_gap = gap is not None and gap[0] <= t_s < gap[1]
        if in_gap:
            if i % 3 == 0:
                out.append(Tick(4 * NS + t_dev * 1000 + 2 * MS))
            continue
        for r in TRACKED_ROLES:
            if rng.random() < 0.05:
                continue
            t_host = max(t_host, 4 * NS + t_dev * 1000 + int(rng.integers(MS, 5 * MS)))
            h = 0.3 * math.sin(t_s + int(r))
            s = TrackerSample(
                role=r,
                t_host_ns=t_host,
                position=np.array([math.sin(t_s), 1.5 - 0.1 * int(r), t_s], dtype=np.float32),
                orientation=np.array([0.0, math.sin(h), 0.0, math.cos(h)], dtype=np.float32),
                t_device_us=t_dev,
                seq=i % 256,
                device_id="fake",
            )
            out.append(s)
    return out
