"""`FrameAssembler`: asynchronous tracker samples → frames on the fixed 30 Hz model grid.

Pure and synchronous: feed it samples (`push`) and clock ticks (`advance`), get frames back. Its
output depends only on that input sequence, so a recording of the inputs (samples plus the ticks
that emitted frames) re-assembles to the same frames bit for bit.

Rules, per role, for the grid time g_k = floor(k · 1e9 / fps) ns on the host clock:
- Sample time: the device time mapped onto the host clock by `ClockOffsetEstimator` when the sample
  carries one (removes USB/serial receive jitter), else the host receive time.
- P = the newest sample at or before g, N = the oldest after it. P exactly at g, or both with
  N − P ≤ `max_interp_gap_ns`: P's value or the lerp/slerp at g (flag OK). Without a usable N but
  with P no older than `lost_after_ns`: hold P (flag HELD). Otherwise the role is LOST and the
  frame is invalid (the held value is still filled in, never used as motion).
- Frame g is emitted as soon as every role has a sample at or after g, or once the clock passes
  g + `max_wait_ns`. Added latency: normally up to one sample period plus transport jitter past g
  (see `bench/ingest.py`); with a silent role it is `max_wait_ns`.
- Order: with device times, an equal time is a duplicate; without, `seq` (mod 256, wrap-aware)
  decides, resynchronising after a `resync_ns` silence. Dropped samples are counted in
  `AssemblerStats`.
- Re-anchor: a tracker's time base starts over (clock mapping and order state forgotten) when its
  sample carries a new `clock_epoch` (the source reconnected or its validator re-anchored) or its
  device time jumps (`ClockJumpDetector`: any step back, or drift from the host clock past 5 s).
  The first valid frame after it is flagged `clock_reanchor`; re-anchors before that frame count
  once in `AssemblerStats.clock_reanchors` (one restarted clock re-anchors all its trackers).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from drivers.base import TRACKED_ROLES, Role, TrackerSample
from drivers.clock import ClockJumpDetector, ClockOffsetEstimator
from drivers.protocol import seq_delta
from model.rotations_np import quat_slerp

NS_PER_S = 1_000_000_000
_NLERP_ABOVE = 0.9995  # |cos θ| above which slerp falls back to normalised lerp


class RoleFlag(enum.IntFlag):
    OK = 0
    HELD = 1  # no bracketing sample: the last value is held
    LOST = 2  # nothing recent: the frame is invalid


@dataclass(frozen=True)
class AssemblerConfig:
    fps: int = 30
    roles: tuple[Role, ...] = TRACKED_ROLES
    max_wait_ns: int = 100_000_000
    max_interp_gap_ns: int = 100_000_000
    lost_after_ns: int = 500_000_000
    resync_ns: int = 200_000_000
    use_device_clock: bool = True
    clock_window_ns: int = 10 * NS_PER_S
    max_backlog_ns: int = 2 * NS_PER_S  # a longer silence skips grid points instead of emitting

    def __post_init__(self) -> None:
        if self.fps <= 0:
            raise ValueError(f"assembler fps must be positive, got {self.fps}")
        if not self.roles or len(set(self.roles)) != len(self.roles):
            raise ValueError(f"assembler roles must be distinct and non-empty, got {self.roles}")
        for name in ("max_wait_ns", "max_interp_gap_ns", "lost_after_ns", "resync_ns"):
            if getattr(self, name) < 0:
                raise ValueError(f"assembler {name} must be ≥ 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Tick:
    """A clock reading fed to the assembler when no sample arrived (lets silent gaps emit)."""

    t_now_ns: int


@dataclass(frozen=True)
class AssembledFrame:
    """One grid frame. positions (R, 3) m, orientations (R, 4) xyzw, flags (R,) `RoleFlag`."""

    index: int
    t_grid_ns: int
    t_capture_ns: int  # host receive time of the newest sample used (0: none used)
    t_assembled_ns: int  # the clock reading (sample receive time or tick) that emitted it
    roles: tuple[Role, ...]
    positions: np.ndarray
    orientations: np.ndarray
    flags: np.ndarray
    clock_reanchor: bool = False  # the first valid frame after a tracker's time base restarted

    @property
    def valid(self) -> bool:
        return not bool(np.any(self.flags & RoleFlag.LOST))

    def role_flag(self, role: Role) -> RoleFlag:
        return RoleFlag(int(self.flags[self.roles.index(role)]))


@dataclass
class AssemblerStats:
    accepted: int = 0
    duplicate: int = 0
    out_of_order: int = 0
    non_finite: int = 0
    unknown_role: int = 0
    frames: int = 0
    invalid_frames: int = 0
    skipped_frames: int = 0
    clock_reanchors: int = 0
    held: dict[Role, int] = field(default_factory=dict)
    lost: dict[Role, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class _Sample:
    t: int  # sample time on the host clock (mapped device time or receive time)
    t_host: int
    position: np.ndarray
    orientation: np.ndarray


@dataclass
class _Track:
    hist: deque[_Sample] = field(default_factory=deque)
    last_seq: int | None = None
    last_device_us: int | None = None
    last_host: int | None = None
    epoch: int | None = None  # the `clock_epoch` of the newest sample
    jumps: ClockJumpDetector = field(default_factory=ClockJumpDetector)


class FrameAssembler:
    def __init__(self, config: AssemblerConfig | None = None) -> None:
        self.config = config or AssemblerConfig()
        self.stats = AssemblerStats()
        self._tracks = {r: _Track() for r in self.config.roles}
        self._clocks: dict[tuple[str, Role], ClockOffsetEstimator] = {}
        self._next_k: int | None = None  # grid index of the next frame to emit
        self._reanchored = False  # a time base restarted since the last valid frame

    def grid_time(self, k: int) -> int:
        return k * NS_PER_S // self.config.fps

    @property
    def next_grid_ns(self) -> int | None:
        return None if self._next_k is None else self.grid_time(self._next_k)

    def feed(self, item: TrackerSample | Tick) -> list[AssembledFrame]:
        return self.advance(item.t_now_ns) if isinstance(item, Tick) else self.push(item)

    def push(self, sample: TrackerSample) -> list[AssembledFrame]:
        """Add one sample (received at `sample.t_host_ns`, the assembler's "now")."""
        now = sample.t_host_ns
        frames = self._emit(now, deadline_only=True)
        t = self._accept(sample)
        if t is not None and self._next_k is None:
            self._next_k = -(-t * self.config.fps // NS_PER_S)  # first grid point ≥ t
        frames += self._emit(now, deadline_only=False)
        return frames

    def advance(self, now_ns: int) -> list[AssembledFrame]:
        """Emit the frames whose wait has expired by `now_ns` (call it when samples stall)."""
        return self._emit(now_ns, deadline_only=False)

    # --- input -----------------------------------------------------------------------------

    def _accept(self, s: TrackerSample) -> int | None:
        track = self._tracks.get(s.role)
        if track is None:
            self.stats.unknown_role += 1
            return None
        pos = np.asarray(s.position, dtype=np.float64)
        quat = np.asarray(s.orientation, dtype=np.float64)
        # Plain floats: for seven numbers this is several times faster than numpy reductions.
        try:
            px, py, pz = pos.tolist()
            qx, qy, qz, qw = quat.tolist()
        except (TypeError, ValueError):  # wrong shape
            px = py = pz = qx = qy = qz = qw = math.nan
        qq = qx * qx + qy * qy + qz * qz + qw * qw
        if not math.isfinite(px + py + pz + qq) or qq == 0.0:  # NaN and ±inf survive the sums
            self.stats.non_finite += 1
            return None
        if self._clock_restarted(track, s):
            self._reanchor(track, s)
        drop = self._order_fault(track, s)
        if drop is not None:
            setattr(self.stats, drop, getattr(self.stats, drop) + 1)
            return None
        t = self._sample_time(s)
        if track.hist and t <= track.hist[-1].t:
            t = track.hist[-1].t + 1  # a shrinking clock offset must not reorder samples
        track.hist.append(_Sample(t, s.t_host_ns, pos, quat))
        track.last_seq, track.last_host = s.seq, s.t_host_ns
        if s.t_device_us is not None:
            track.last_device_us = s.t_device_us
        self.stats.accepted += 1
        return t

    def _clock_restarted(self, track: _Track, s: TrackerSample) -> bool:
        new_epoch = track.epoch is not None and s.clock_epoch != track.epoch
        track.epoch = s.clock_epoch
        jumped = s.t_device_us is not None and track.jumps.jumped(s.t_device_us, s.t_host_ns)
        return new_epoch or jumped

    def _reanchor(self, track: _Track, s: TrackerSample) -> None:
        """Start the tracker's time base over from `s` (its old device times mean nothing now)."""
        track.last_device_us = track.last_seq = None
        self._clocks.pop((s.device_id, s.role), None)
        if not self._reanchored:
            self._reanchored = True
            self.stats.clock_reanchors += 1

    def _order_fault(self, track: _Track, s: TrackerSample) -> str | None:
        if s.t_device_us is not None and track.last_device_us is not None:
            # An older device time never gets here: it re-anchored the track.
            return "duplicate" if s.t_device_us == track.last_device_us else None
        if s.seq is not None and track.last_seq is not None:
            d = seq_delta(s.seq, track.last_seq)
            silent = track.last_host is not None and s.t_host_ns - track.last_host > (
                self.config.resync_ns
            )
            if d == 0 and not silent:
                return "duplicate"
            if d < 0 and not silent:
                return "out_of_order"
        return None

    def _sample_time(self, s: TrackerSample) -> int:
        if s.t_device_us is None or not self.config.use_device_clock:
            return s.t_host_ns
        key = (s.device_id, s.role)
        est = self._clocks.get(key)
        if est is None:
            est = self._clocks[key] = ClockOffsetEstimator(self.config.clock_window_ns)
        est.update(s.t_device_us, s.t_host_ns)
        return est.to_host_ns(s.t_device_us)

    # --- output ----------------------------------------------------------------------------

    def _emit(self, now: int, *, deadline_only: bool) -> list[AssembledFrame]:
        frames: list[AssembledFrame] = []
        if self._next_k is None:
            return frames
        wait = self.config.max_wait_ns
        if now >= self.grid_time(self._next_k) + wait:
            self._skip_backlog(now)
        while True:
            g = self.grid_time(self._next_k)
            expired = now >= g + wait
            if not expired and (deadline_only or not self._all_reached(g)):
                break
            frames.append(self._make_frame(self._next_k, g, now))
            self._next_k += 1
            self._prune(self.grid_time(self._next_k))
        return frames

    def _skip_backlog(self, now: int) -> None:
        """After a silence longer than `max_backlog_ns`, jump the grid instead of emitting it."""
        assert self._next_k is not None
        cfg = self.config
        oldest = now - cfg.max_wait_ns - cfg.max_backlog_ns  # the oldest grid time still emitted
        if self.grid_time(self._next_k) < oldest:
            target = -(-oldest * cfg.fps // NS_PER_S)
            self.stats.skipped_frames += target - self._next_k
            self._next_k = target
            self._prune(self.grid_time(target))

    def _all_reached(self, g: int) -> bool:
        return all(tr.hist and tr.hist[-1].t >= g for tr in self._tracks.values())

    def _prune(self, g_next: int) -> None:
        """Drop samples no later frame can use: keep the newest one at or before g_next onwards."""
        for tr in self._tracks.values():
            h = tr.hist
            while len(h) >= 2 and h[1].t <= g_next:
                h.popleft()

    def _make_frame(self, k: int, g: int, now: int) -> AssembledFrame:
        n = len(self.config.roles)
        pos = np.zeros((n, 3))
        quat = np.zeros((n, 4))
        quat[:, 3] = 1.0
        flags = np.zeros(n, dtype=np.uint8)
        t_capture = 0
        for i, role in enumerate(self.config.roles):
            flag, p, q, used = self._role_at(self._tracks[role], g)
            flags[i] = flag
            if p is not None and q is not None:
                pos[i], quat[i] = p, q
            t_capture = max(t_capture, used)
            if flag & RoleFlag.LOST:
                self.stats.lost[role] = self.stats.lost.get(role, 0) + 1
            elif flag & RoleFlag.HELD:
                self.stats.held[role] = self.stats.held.get(role, 0) + 1
        frame = AssembledFrame(k, g, t_capture, now, self.config.roles, pos, quat, flags)
        if frame.valid and self._reanchored:
            frame = dataclasses.replace(frame, clock_reanchor=True)
            self._reanchored = False
        self.stats.frames += 1
        self.stats.invalid_frames += 0 if frame.valid else 1
        return frame

    def _role_at(
        self, tr: _Track, g: int
    ) -> tuple[RoleFlag, np.ndarray | None, np.ndarray | None, int]:
        prev: _Sample | None = None
        nxt: _Sample | None = None
        for smp in tr.hist:
            if smp.t > g:
                nxt = smp
                break
            prev = smp
        cfg = self.config
        if prev is None or g - prev.t > cfg.lost_after_ns:
            held = prev or nxt
            if held is None:
                return RoleFlag.LOST, None, None, 0
            return RoleFlag.LOST, held.position, held.orientation, 0
        if prev.t == g:
            return RoleFlag.OK, prev.position, prev.orientation, prev.t_host
        if nxt is not None and nxt.t - prev.t <= cfg.max_interp_gap_ns:
            a = (g - prev.t) / (nxt.t - prev.t)
            p = prev.position + a * (nxt.position - prev.position)
            q = slerp(prev.orientation, nxt.orientation, a)
            return RoleFlag.OK, p, q, max(prev.t_host, nxt.t_host)
        return RoleFlag.HELD, prev.position, prev.orientation, prev.t_host


def slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Unit quaternion on the short arc from a to b at fraction t (inputs need not be unit)."""
    # Nearly parallel: normalised lerp avoids dividing by sin(θ) ≈ 0.
    return quat_slerp(a, b, t, nlerp_above=_NLERP_ABOVE)
