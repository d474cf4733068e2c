"""The inputs of bench/latency.py: one distinct tracker recording per session, with ground truth.

With `../shared/data`: the longest clips of CMU subject 02 (a second lab, none of it in the
shipped model's training data), each retargeted onto SMPL-22, cut to at most `max_clip_s`, played
forward then back (a looped replay then continues without a jump: looping a clip as it is
teleports the trackers back at every pass) and written by `replay.convert.write_recording`, which
is what `s2stream data to-recording` does: 90 Hz head and wrist samples with seeded noise, the
assembled frames and the ground-truth motion on its own channel.

Without it: `assets/demo.mcap` (a 2.8 s walk) cut at distinct offsets: copy i starts 1/n of the
way further in and wraps around to where it started, its ground truth moved along; each copy
jumps at the wrap and at every loop, which the output says.

A recording's device time and the motion's time are one clock: the converter stamps the sample of
pose time t with device time `t0_device_us + t` and the ground truth at host time `t0_host_ns + t`,
so `pose_ns = device_ns + pose_offset_ns` (both from the converter settings in the metadata).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.base import TrackerSample
from model.data.readers import read_mocap
from model.data.retarget import retarget
from replay.convert import ConvertOptions, write_recording
from replay.passes import PASS_GAP_NS
from replay.reader import read_recording
from replay.recorder import Recorder, RecorderState

REPO = Path(__file__).resolve().parents[1]
SHARED_CMU = REPO.parent / "shared" / "data" / "mocap" / "cmu-02"
DEMO = REPO / "assets" / "demo.mcap"
# Tracker realism of the made recordings (the demo recording's noise, without its dropouts: the
# player adds the receive jitter).
CONVERT = ConvertOptions(position_noise_m=0.002, rotation_noise_deg=0.5)


@dataclass(frozen=True)
class Truth:
    """Ground-truth joints (T, 22, 3) at `pose_ns` (T,), the recording's host clock, sorted."""

    pose_ns: np.ndarray
    joints: np.ndarray
    pose_offset_ns: int  # pose_ns of a sample = its device time (ns) + this

    def joints_at(self, pose_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joints linearly interpolated at each time, and which times lie inside the truth."""
        t = self.pose_ns
        inside = (pose_ns >= t[0]) & (pose_ns <= t[-1])
        i = np.clip(np.searchsorted(t, pose_ns, side="right") - 1, 0, len(t) - 2)
        a = np.clip((pose_ns - t[i]) / (t[i + 1] - t[i]), 0.0, 1.0)[:, None, None]
        return (1 - a) * self.joints[i] + a * self.joints[i + 1], inside


@dataclass(frozen=True)
class BenchInput:
    name: str
    path: Path
    origin: str  # what it was made from
    pass_s: float  # one pass of the looped replay (the recording plus the player's pass gap)
    truth: Truth | None


def make_inputs(
    out_dir: Path, count: int, *, max_clip_s: float = 12.0, clips: list[Path] | None = None
) -> tuple[str, list[BenchInput]]:
    """`count` inputs under `out_dir` (distinct while there are enough clips: `clips`, else the
    CMU ones) and a line saying what they are."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if not clips and SHARED_CMU.is_dir():
        clips = _longest(sorted(SHARED_CMU.glob("*.amc.gz")), count)
        where = f"CMU subject 02 clips from {SHARED_CMU} (the {len(clips)} longest files)"
    else:
        where = f"{len(clips or [])} given clips"
    if clips:
        made = [_from_mocap(c, out_dir, i, max_clip_s) for i, c in enumerate(clips[:count])]
        made = [made[i % len(made)] for i in range(count)]  # more sessions than clips: reuse
        kind = (
            f"{where}, cut to {max_clip_s:g} s, forward then back, {CONVERT.rate_hz:g} Hz, noise "
            f"{CONVERT.position_noise_m * 1000:g} mm / {CONVERT.rotation_noise_deg:g} deg"
        )
        return kind, made
    made = [_demo_at(out_dir, i, count) for i in range(count)]
    kind = (
        f"FALLBACK: {SHARED_CMU} is absent, so assets/demo.mcap cut at {count} distinct offsets "
        "(a 2.8 s walk: every copy jumps at its wrap and at every loop)"
    )
    return kind, made


def load_truth(path: Path) -> Truth | None:
    """The recording's ground-truth channel, or None without one or without converter times."""
    rec = read_recording(path)
    conv = (rec.session.config or {}).get("converter") if rec.session else None
    if not rec.ground_truth or not isinstance(conv, dict):
        return None
    gt = sorted(rec.ground_truth, key=lambda p: p.t_capture_ns)
    offset = int(conv["t0_host_ns"]) - int(conv["t0_device_us"]) * 1000
    if any(p.joints is None for p in gt):
        return None
    return Truth(
        np.array([p.t_capture_ns for p in gt], dtype=np.int64),
        np.stack([np.asarray(p.joints, dtype=np.float64) for p in gt]),
        offset,
    )


def _longest(files: list[Path], count: int) -> list[Path]:
    """The `count` largest files: for one subject's AMC motions, the longest."""
    return sorted(files, key=lambda f: (-f.stat().st_size, f.name))[:count]


def _from_mocap(file: Path, out_dir: Path, i: int, max_clip_s: float) -> BenchInput:
    clip = retarget(read_mocap(file))  # an AMC file's ASF: the subject's, beside it
    n = min(clip.num_frames, int(max_clip_s * clip.fps) + 1)
    there_and_back = np.r_[0:n, n - 2 : 0 : -1]
    clip = dataclasses.replace(
        clip,
        local_quat=clip.local_quat[there_and_back],
        root_translation=clip.root_translation[there_and_back],
    )
    name = file.name.split(".")[0]
    out = out_dir / f"{i:02d}-{name}.mcap"
    if not out.exists():
        write_recording(
            clip, out, dataclasses.replace(CONVERT, seed=i), source=file.name, version="bench"
        )
    return _input(name, out, f"{file.name}, first {(n - 1) / clip.fps:.1f} s, forward then back")


def _demo_at(out_dir: Path, i: int, count: int) -> BenchInput:
    out = out_dir / f"demo-{i}of{count}.mcap"
    if not out.exists():
        write_rotated(DEMO, out, i / count)
    return _input(f"demo@{i}/{count}", out, f"assets/demo.mcap from {i}/{count} of its length")


def _input(name: str, path: Path, origin: str) -> BenchInput:
    rec = read_recording(path)
    t = [s.t_host_ns for s in rec.inputs if isinstance(s, TrackerSample)]
    pass_s = (max(t) - min(t) + PASS_GAP_NS) / 1e9
    return BenchInput(name, path, origin, pass_s, load_truth(path))


def write_rotated(src: Path, out: Path, fraction: float) -> None:
    """A copy of `src` that starts `fraction` of its length in and wraps around to its start.

    Samples and ground truth before the cut move one pass later (its span plus the player's pass
    gap, a whole number of microseconds so device times move with them), so device time still
    grows and `pose = device + offset` still holds.
    """
    if not 0 <= fraction < 1:
        raise ValueError(f"offset fraction must be in [0, 1), got {fraction}")
    rec = read_recording(src)
    samples = [s for s in rec.inputs if isinstance(s, TrackerSample)]
    if not samples or rec.session is None or any(s.t_device_us is None for s in samples):
        raise ValueError(f"{src}: needs samples with device times and session metadata")
    dev = [int(s.t_device_us or 0) for s in samples]
    host = [s.t_host_ns for s in samples]
    shift_ns = -(-(max(host) - min(host) + PASS_GAP_NS) // 1000) * 1000
    cut_dev = min(dev) + round(fraction * (max(dev) - min(dev)))
    original = load_truth(src)
    pose_cut = None if original is None else cut_dev * 1000 + original.pose_offset_ns
    moved = [_later(s, shift_ns) if (s.t_device_us or 0) < cut_dev else s for s in samples]
    truth = [
        dataclasses.replace(
            p, t_capture_ns=p.t_capture_ns + shift_ns, t_publish_ns=p.t_publish_ns + shift_ns
        )
        if pose_cut is not None and p.t_capture_ns < pose_cut
        else p
        for p in rec.ground_truth
    ]
    meta = dataclasses.replace(
        rec.session, extra={**rec.session.extra, "bench_cut": f"{fraction:.4f} of {src.name}"}
    )
    with Recorder(out, meta) as w:
        for p in sorted(truth, key=lambda p: p.t_capture_ns):
            w.write_ground_truth(p)
        for s in sorted(moved, key=lambda s: s.t_host_ns):
            w.write_sample(s)
    if w.status.state is not RecorderState.CLOSED:
        raise OSError(w.status.error or f"could not write {out}")


def _later(s: TrackerSample, shift_ns: int) -> TrackerSample:
    return dataclasses.replace(
        s, t_host_ns=s.t_host_ns + shift_ns, t_device_us=(s.t_device_us or 0) + shift_ns // 1000
    )
