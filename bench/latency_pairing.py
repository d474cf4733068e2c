"""Which moment of its input each published frame shows (bench/latency.py).

A published frame carries host times only; t_capture_ns is when the HID driver read the newest
tracker sample the frame used. The server's assembler puts each sample at its device time mapped
onto the host clock by a per-tracker offset, the windowed minimum of (receive − device)
(`drivers.clock.ClockOffsetEstimator`), and builds grid frame g (host ns, k · 1e9 // 30) from the
samples mapped around g. So frame g shows device time g − offset, and the recording's converter
ties device time to the motion's time (`bench.latency_inputs`).

1. Grid: g is the last grid time before t_capture: the samples after g that the frame waits for
   are at most one sample period past g, plus the receive delay. A delay past two periods puts a
   frame one grid point late, never early (held frames, whose t_capture may be before g, are left
   out), so going backwards each frame's grid index is also capped at the next frame's minus one.
2. Offset: measured, not guessed. A short server-side recording of each session during the
   warm-up (the probe) holds the receive and device time of every sample; the minimum of their
   difference per tracker is the server's offset, which in steady state moves only with the least
   receive delay (the probe reports how far its two halves disagree). The probe's frames and poses
   also give the true grid of the frames published meanwhile, which checks step 1.
3. Passes: a looped replay moves each pass by the recording's span plus the player's pass gap, in
   host time and in whole microseconds of device time (`replay.passes.PassShifter`); taking the
   pass's shift off gives the recording's own device time. Grid points between two passes show no
   moment of the recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.base import TrackerSample
from replay.passes import PASS_GAP_NS
from replay.reader import iter_inputs, read_recording
from service.wire import FrameFlag

NS = 1_000_000_000


def grid_index(t_capture_ns: np.ndarray, fps: int) -> np.ndarray:
    """Per frame (in publish order), the last grid index k (time k · 1e9 // fps) before its
    t_capture, capped below the next frame's (step 1)."""
    t = np.asarray(t_capture_ns, dtype=np.int64)
    k = t * fps // NS
    k -= (k * NS // fps >= t).astype(np.int64)
    for i in range(len(k) - 2, -1, -1):
        k[i] = min(k[i], k[i + 1] - 1)
    return k


def grid_time(k: np.ndarray, fps: int) -> np.ndarray:
    return np.asarray(k, dtype=np.int64) * NS // fps


@dataclass(frozen=True)
class Probe:
    """What one probe recording says about its session's clock and frames."""

    offsets_ns: dict[int, int]  # tracker role → the server's offset (receive − device)
    halves_disagree_ms: float  # largest change of an offset between the probe's two halves
    samples: int
    grid_checked: int  # published frames of the probe whose true grid time is known
    grid_wrong: int  # of those, how many step 1 puts elsewhere

    def describe(self) -> dict[str, float | int]:
        return {
            "samples": self.samples,
            "offset_halves_disagree_ms": round(self.halves_disagree_ms, 3),
            "grid_checked": self.grid_checked,
            "grid_wrong": self.grid_wrong,
        }


def read_probe(path: Path, fps: int) -> Probe:
    rec = read_recording(path)
    samples = [s for s in rec.inputs if isinstance(s, TrackerSample) and s.t_device_us is not None]
    if not samples:
        raise ValueError(f"probe {path} recorded no samples with device times")
    by_role: dict[int, list[tuple[int, int]]] = {}
    for s in samples:
        by_role.setdefault(int(s.role), []).append(
            (s.t_host_ns, s.t_host_ns - (s.t_device_us or 0) * 1000)
        )
    offsets: dict[int, int] = {}
    disagree = 0.0
    for role, rows in by_role.items():
        diffs = np.array([d for _, d in rows], dtype=np.int64)
        half = len(diffs) // 2
        offsets[role] = int(diffs.min())
        if half:
            disagree = max(disagree, abs(int(diffs[:half].min()) - int(diffs[half:].min())) / 1e6)
    grid_of = {f.t_capture_ns: f.t_grid_ns for f in rec.frames}
    poses = [p for p in rec.poses if p.t_capture_ns in grid_of and not p.flags & FrameFlag.HELD]
    k = grid_index(np.array([p.t_capture_ns for p in poses], dtype=np.int64), fps)
    wrong = int(np.sum(grid_time(k, fps) != np.array([grid_of[p.t_capture_ns] for p in poses])))
    return Probe(offsets, disagree, len(samples), len(poses), wrong)


def device_time_at(grid_ns: np.ndarray, probe: Probe) -> np.ndarray:
    """The device time (ns) each grid time shows, averaged over the trackers (step 2)."""
    offset = float(np.mean(list(probe.offsets_ns.values())))
    return np.asarray(grid_ns, dtype=np.int64) - offset


@dataclass(frozen=True)
class Passes:
    """The recording's device-time extent and how far each pass of its loop moves it."""

    first_device_ns: int
    last_device_ns: int
    pass_ns: int  # host time one pass moves by: the recording's span plus the pass gap

    @classmethod
    def of(cls, recording: Path) -> Passes:
        host: list[int] = []
        dev: list[int] = []
        for item in iter_inputs(recording):
            if isinstance(item, TrackerSample):
                host.append(item.t_host_ns)
                if item.t_device_us is not None:
                    dev.append(item.t_device_us * 1000)
        if not host or not dev:
            raise ValueError(f"{recording}: needs samples with device times")
        # The player takes a pass's first and last sample in play order (PassShifter).
        return cls(min(dev), max(dev), host[-1] - host[0] + PASS_GAP_NS)

    def device_shift_ns(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.int64) * self.pass_ns // 1000) * 1000

    def locate(self, device_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pass index, the recording's own device time, inside a pass) per device time."""
        d = np.asarray(device_ns, dtype=np.float64)
        p = np.maximum(np.floor((d - self.first_device_ns) / self.pass_ns), 0).astype(np.int64)
        own = d - self.device_shift_ns(p)
        inside = (own >= self.first_device_ns) & (own <= self.last_device_ns)
        return p, own, inside
