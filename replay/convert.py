"""Mocap file → tracker recording: what three trackers would have reported for that motion.

read_mocap → retarget (SMPL-22, 30 fps) → FK head/wrist poses (joints 15, 20, 21) → samples at the
device rate (lerp/slerp between the 30 Hz poses) with, all seeded: Gaussian position noise (m) and
rotation noise (deg, about a random axis), receive-time jitter (ms, on top of a fixed transport
latency; the transport stays FIFO), dropouts (each sample lost with probability p), and bursts
(a tracker silent for WIDTH seconds every PERIOD seconds from START: `Burst`). Each sensor counts
`seq` mod 256 and stamps `device_time_us`. The recording holds the raw samples, the
frames the assembler makes of them (re-assembling from the samples gives them bit for bit), the
ground-truth SMPL motion on its own channel for evaluation, and identity calibration.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.assembler import FrameAssembler
from drivers.base import TRACKED_ROLES, Role, TrackerSample
from drivers.calibration import Calibration
from model import rotations_np as rot
from model.data.clip import SmplClip
from model.data.readers import read_mocap
from model.data.retarget import retarget
from replay.recorder import Recorder, RecorderState
from replay.schemas import PoseRecord, SessionMeta

NS_PER_S = 1_000_000_000
BURST_FORM = "ROLE:WIDTH@PERIOD[+START]"
BURST_START_S = 1.0  # default START: the first second stays tracked, so the stream starts clean
_BURST_RE = re.compile(r"^\s*([A-Za-z_]+)\s*:\s*([^@]+)@([^+]+)(?:\+(.+))?$")
_ROLE_ALIASES = {"left": Role.LEFT_HAND, "right": Role.RIGHT_HAND}


@dataclass(frozen=True)
class Burst:
    """One tracker silent for `width_s` every `period_s` seconds from `start_s` (clip time, the
    device clock's: the span [start + n·period, start + n·period + width) for n = 0, 1, …)."""

    role: Role
    width_s: float
    period_s: float
    start_s: float = BURST_START_S

    def __post_init__(self) -> None:
        if not np.isfinite([self.width_s, self.period_s, self.start_s]).all():
            raise ValueError(f"burst times must be finite, got {self.spec()}")
        if not 0 < self.width_s < self.period_s:
            # A width of the whole period would be a tracker that never comes back.
            raise ValueError(f"burst width must be > 0 and below its period, got {self.spec()}")
        if self.start_s < 0:
            raise ValueError(f"burst start must be ≥ 0, got {self.spec()}")

    @classmethod
    def parse(cls, text: str) -> Burst:
        """`head:0.5@2` (0.5 s every 2 s from 1 s), `left_hand:0.2@2+0` (from 0 s)."""
        m = _BURST_RE.match(text)
        if m is None:
            raise ValueError(f"bad burst {text!r}: expected {BURST_FORM}, e.g. head:0.5@2")
        name, *numbers = m.groups()
        role = _burst_role(name)
        if role is None:
            accepted = ", ".join([*(r.wire_name for r in TRACKED_ROLES), *_ROLE_ALIASES])
            raise ValueError(f"bad burst {text!r}: unknown role {name!r}; accepted: {accepted}")
        try:
            width, period, start = (float(x) if x else BURST_START_S for x in numbers)
        except ValueError:
            raise ValueError(
                f"bad burst {text!r}: WIDTH, PERIOD and START are seconds, e.g. head:0.5@2+1"
            ) from None
        try:
            return cls(role, width, period, start)
        except ValueError as exc:
            raise ValueError(f"bad burst {text!r}: {exc}") from None

    def spec(self) -> str:
        return f"{self.role.wire_name}:{self.width_s:g}@{self.period_s:g}+{self.start_s:g}"

    def silent(self, t_us: np.ndarray) -> np.ndarray:
        """Which clip times (integer µs, as the device clock stamps them) fall in a burst."""
        start, width, period = (round(x * 1e6) for x in (self.start_s, self.width_s, self.period_s))
        t = np.asarray(t_us, dtype=np.int64)
        return np.asarray((t >= start) & ((t - start) % period < width))


def _burst_role(name: str) -> Role | None:
    role = _ROLE_ALIASES.get(name.lower())
    if role is not None:
        return role
    try:
        role = Role.from_name(name)
    except ValueError:
        return None
    return role if role in TRACKED_ROLES else None


@dataclass(frozen=True)
class ConvertOptions:
    rate_hz: float = 90.0
    position_noise_m: float = 0.0
    rotation_noise_deg: float = 0.0
    jitter_ms: float = 0.0
    dropout: float = 0.0
    seed: int = 0
    bursts: tuple[Burst, ...] = ()
    latency_ms: float = 2.0
    t0_host_ns: int = 10 * NS_PER_S  # host clock at the clip's first frame (minus latency)
    t0_device_us: int = 1_000_000

    def __post_init__(self) -> None:
        if not 1 <= self.rate_hz <= 2000:
            raise ValueError(f"device rate must be within 1..2000 Hz, got {self.rate_hz}")
        for name in ("position_noise_m", "rotation_noise_deg", "jitter_ms", "latency_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be ≥ 0, got {getattr(self, name)}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be within [0, 1), got {self.dropout}")

    def describe(self) -> dict[str, Any]:
        """The options as the recording's metadata keeps them (bursts as their specs, and left
        out when there are none, so older recordings' metadata reads the same)."""
        out = asdict(self)
        out.pop("bursts")
        if self.bursts:
            out["bursts"] = [b.spec() for b in self.bursts]
        return out


@dataclass(frozen=True)
class ConvertResult:
    samples: int
    dropped: int  # every sample not emitted: dropouts and bursts
    frames: int
    ground_truth: int
    duration_s: float
    silenced: int = 0  # of `dropped`, the samples inside a burst


def device_count(clip: SmplClip, rate_hz: float) -> int:
    """Device ticks within the clip: t = k / rate for every t up to the last frame's time."""
    return int(np.floor((clip.num_frames - 1) / clip.fps * rate_hz + 1e-9)) + 1


def device_samples(clip: SmplClip, opts: ConvertOptions) -> list[TrackerSample]:
    """The tracker samples, in receive (host time) order."""
    rng = np.random.default_rng(opts.seed)
    pos30, quat30 = clip.tracker_poses()  # (T, 3, 3), (T, 3, 4)
    n = device_count(clip, opts.rate_hz)
    t = np.arange(n) / opts.rate_hz  # seconds from the first frame
    f = t * clip.fps
    i0 = np.minimum(np.floor(f + 1e-9).astype(int), clip.num_frames - 1)
    i1 = np.minimum(i0 + 1, clip.num_frames - 1)
    a = np.clip(f - i0, 0.0, 1.0)
    pos = pos30[i0] + a[:, None, None] * (pos30[i1] - pos30[i0])
    quat = rot.quat_slerp(quat30[i0], quat30[i1], a[:, None, None])
    pos = pos + rng.normal(scale=opts.position_noise_m, size=pos.shape)
    if opts.rotation_noise_deg > 0:
        aa = rng.normal(scale=np.deg2rad(opts.rotation_noise_deg), size=pos.shape)
        quat = rot.quat_mul(quat, rot.axis_angle_to_quat(aa))
    delay = (
        rng.uniform(0.0, opts.jitter_ms * 1e6, size=(n, 3)) if opts.jitter_ms else np.zeros((n, 3))
    )
    keep = rng.random((n, 3)) >= opts.dropout
    t_us = _tick_us(n, opts.rate_hz)
    # After every random draw: a burst changes no other sample's value or device time.
    keep &= ~burst_mask(t_us, opts.bursts)
    out: list[TrackerSample] = []
    t_host = 0
    for k in range(n):
        dev_us = opts.t0_device_us + int(t_us[k])
        for r, role in enumerate(TRACKED_ROLES):
            if not keep[k, r]:
                continue
            due = opts.t0_host_ns + round((t[k] + opts.latency_ms * 1e-3) * 1e9) + int(delay[k, r])
            t_host = max(t_host, due)  # one FIFO transport: a late packet delays the next ones
            out.append(
                TrackerSample(
                    role=role,
                    t_host_ns=t_host,
                    position=pos[k, r].copy(),
                    orientation=quat[k, r].copy(),
                    t_device_us=dev_us,
                    seq=k % 256,
                    device_id="mocap",
                )
            )
    return out


def burst_mask(t_us: np.ndarray, bursts: tuple[Burst, ...]) -> np.ndarray:
    """(n, roles) True where a role is silent at clip time t_us (µs from the first frame)."""
    silent = np.zeros((len(t_us), len(TRACKED_ROLES)), dtype=bool)
    for b in bursts:
        silent[:, TRACKED_ROLES.index(b.role)] |= b.silent(t_us)
    return silent


def ground_truth(clip: SmplClip, opts: ConvertOptions) -> list[PoseRecord]:
    """The clip's own frames on the recording's host clock (the time each pose happened)."""
    _, joints = clip.fk()
    return [
        PoseRecord(
            seq=k,
            t_capture_ns=opts.t0_host_ns + round(k / clip.fps * 1e9),
            t_publish_ns=opts.t0_host_ns + round(k / clip.fps * 1e9),
            root_translation=clip.root_translation[k],
            rotations=clip.local_quat[k],
            joints=joints[k],
        )
        for k in range(clip.num_frames)
    ]


def write_recording(
    clip: SmplClip, out: str | Path, opts: ConvertOptions, *, source: str, version: str
) -> ConvertResult:
    samples = device_samples(clip, opts)
    truth = ground_truth(clip, opts)
    meta = SessionMeta(
        software_version=version,
        source_url=f"mocap:{source}",
        config={"converter": opts.describe(), "clip_fps": clip.fps, "clip_frames": clip.num_frames},
        calibration=Calibration.identity().to_json(),
        extra={"clip_meta": json.dumps(clip.meta, sort_keys=True)},
    )
    asm = FrameAssembler()
    frames = 0
    with Recorder(out, meta, skeleton_offsets=clip.offsets) as rec:
        for p in truth:
            rec.write_ground_truth(p)
        for s in samples:
            rec.write_sample(s)
            for fr in asm.push(s):
                rec.write_frame(fr)
                frames += 1
        if samples:  # let the last grid points' wait expire, as a live session's clock would
            t_end = samples[-1].t_host_ns + asm.config.max_wait_ns
            tail = asm.advance(t_end)
            if tail:
                rec.write_tick(t_end)
            for fr in tail:
                rec.write_frame(fr)
                frames += 1
    if rec.status.state is not RecorderState.CLOSED:
        raise OSError(rec.status.error or f"recording {out} failed")
    n = device_count(clip, opts.rate_hz)
    return ConvertResult(
        samples=len(samples),
        dropped=len(TRACKED_ROLES) * n - len(samples),
        frames=frames,
        ground_truth=len(truth),
        duration_s=(clip.num_frames - 1) / clip.fps,
        silenced=int(burst_mask(_tick_us(n, opts.rate_hz), opts.bursts).sum()),
    )


def _tick_us(n: int, rate_hz: float) -> np.ndarray:
    return np.asarray(np.round(np.arange(n) / rate_hz * 1e6).astype(np.int64))


def convert_file(
    path: str | Path,
    out: str | Path,
    opts: ConvertOptions,
    *,
    asf: str | Path | None = None,
    version: str = "",
) -> ConvertResult:
    """Read, retarget and write: `path` is any mocap file `read_mocap` accepts."""
    clip = retarget(read_mocap(path, asf=asf))
    return write_recording(clip, out, opts, source=Path(path).name, version=version)
