"""Tracking loss through the real path: what lost samples, silent trackers, noise and jitter cost.

Per clip and condition: the clip goes through the converter (`replay.convert.write_recording`,
what `s2stream data to-recording` does: 90 Hz head and wrist samples, seeded corruptions, the
ground truth on its own channel) into a recording; a REAL `s2stream serve` (shipped model, the
service's default settings and scene) plays it once through `replay+hid:` (fake HID hub → the real
HID driver → assembler → model), the session recording itself server-side, and one binary
WebSocket subscriber (world positions, from seq 0) takes every published frame until the session
has `ended`. One session at a time: run it on a quiet machine.

Pairing, by grid time: each published frame is matched to the assembled frame it was made from
(the server recording's frames, in order, by t_capture and t_assembled); grid frame g shows, for
each of its tracked (OK) roles, the device time at g between the two samples around it, each
sample placed on the host clock as the server's assembler placed it (device time plus its
windowed-minimum offset, replayed from the recorded samples), averaged over those roles; the
converter ties device time to the ground truth's clock. Ground truth is interpolated there.

Columns (per condition, pooled over the clips):

- MPJPE and Lower PE (mm; `model.metrics`, LOWER_JOINTS): over the published frames that show a
  moment within the clip (each shows one ground-truth frame; frames held after the last sample
  show none). Frames never published are not scored: they are the `published` column, the share
  of ground-truth frames whose moment (to half a frame) some published frame shows. Pooled over
  the frames of all clips.
- max excess step (mm): over every pair of successive published frames and every joint (wrists
  included), the published joint's step minus the ground truth's step between the same two
  moments; the largest over clips. Pairs with unpublished grid points between them count too (a
  client sees that jump, e.g. when a stream restarts after `tracking_lost`); the JSON also splits
  it into `max_excess_step_consecutive_mm` (consecutive grid points) and
  `max_excess_step_across_gaps_mm`.
- lag (ms): the time shift τ that minimises the mean distance between the published head joint at
  moment t and the tracked head (the clip's head joint, which the converter's head tracker
  follows) at t − τ, searched over ±250 ms in 0.5 ms steps and refined by a parabola; positive:
  the published head trails the tracker. Mean over clips; the clean row's is the reference.
- t_capture → t_publish p50 (ms): over all published frames of the condition.

    .venv/bin/python bench/tracking_loss.py --out bench/results/tracking_loss.json
    .venv/bin/python bench/tracking_loss.py --clips dataset-2_walk_normal_004 \\
        --conditions clean,head-burst-0.5 --out /tmp/tl.json

JSON into `--out` (or on stdout), the markdown table on stdout (on stderr when the JSON is on
stdout), progress on stderr. Clips not found under ../shared/data (or, for CMU 02_01, the shipped
copy in assets/cmu) are skipped with a message, and listed in the JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/tracking_loss.py`: make `bench.*` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.latency import emit
from bench.latency_inputs import Truth, load_truth
from bench.latency_level import FrameLog, subscribe
from bench.latency_report import STAGES
from bench.latency_server import Server, ServerSpec
from drivers.assembler import AssembledFrame, RoleFlag
from drivers.base import TRACKED_ROLES, Role, TrackerSample
from drivers.clock import ClockOffsetEstimator
from model.data.clip import SmplClip
from model.metrics import LOWER_JOINTS, joint_position_error_mm
from model.skeleton import HEAD, TRACKER_JOINTS
from replay.convert import Burst, ConvertOptions
from replay.reader import Recording
from service.client import RestClient, ServiceError
from service.wire import FrameFlag

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "mocap"
CLIP_DIRS = (
    SHARED / "bandai-namco-2",
    SHARED / "bandai-namco-1",
    SHARED / "cmu-02",
    REPO / "assets" / "cmu",  # CMU 02_01 is shipped
)
CLIPS = (
    "dataset-2_walk_normal_004",
    "dataset-2_run_normal_022",
    "dataset-2_wave-right-hand_normal_003",
    "02_01",
)
BURST_WIDTHS_S = (0.2, 0.5, 1.0)
BURST_PERIOD_S, BURST_START_S = 2.0, 1.0
LAG_SEARCH_MS, LAG_STEP_MS = 250.0, 0.5
NS = 1_000_000_000
HALF_FRAME_NS = NS / 60  # the ground truth is at 30 fps (what `retarget` makes)
MM = 1000.0
RULES = {
    "pairing": "published frame → its assembled frame (server recording, in order, by t_capture "
    "and t_assembled) → per OK role, the device time at the grid time between the two samples "
    "around it, placed on the host clock as the server's assembler placed them, averaged → the "
    "ground truth's clock (converter settings); ground truth interpolated there",
    "mpjpe_mm": "over the published frames showing a moment within the clip (22 joints, world "
    "positions); unpublished ground-truth frames are not scored but counted in published_share; "
    "pooled over the clips' frames",
    "lower_pe_mm": "as mpjpe_mm over model.metrics.LOWER_JOINTS",
    "published_share": "ground-truth frames whose moment (to half a frame) a published frame "
    "shows, over all ground-truth frames",
    "max_excess_step_mm": "max over pairs of successive published frames and over all 22 joints "
    "of (published step − ground-truth step between the same moments); max over clips. "
    "*_consecutive_mm / *_across_gaps_mm: the pairs of consecutive grid points / with unpublished "
    "grid points between them",
    "lag_ms": f"the shift τ minimising the mean distance of the published head at t to the "
    f"tracked (ground-truth) head at t − τ, ±{LAG_SEARCH_MS:g} ms in {LAG_STEP_MS:g} ms steps, "
    "parabola-refined; positive = published trails; mean over clips",
    "capture_to_publish_p50_ms": "median of t_publish − t_capture over the published frames",
}


# --- conditions -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Condition:
    name: str
    converter: dict[str, Any] = field(default_factory=dict)  # ConvertOptions fields but the seed

    def options(self, seed: int) -> ConvertOptions:
        return ConvertOptions(seed=seed, **self.converter)

    def describe(self) -> dict[str, Any]:
        out = {k: v for k, v in self.converter.items() if k != "bursts"}
        if "bursts" in self.converter:
            out["bursts"] = [b.spec() for b in self.converter["bursts"]]
        return out


def all_conditions() -> tuple[Condition, ...]:
    """The rows, in table order."""
    rows = [Condition("clean"), Condition("dropout-0.1", {"dropout": 0.1})]
    rows.append(Condition("dropout-0.3", {"dropout": 0.3}))
    for role in TRACKED_ROLES:
        for width in BURST_WIDTHS_S:
            burst = Burst(role, width, BURST_PERIOD_S, BURST_START_S)
            rows.append(Condition(f"{role.wire_name}-burst-{width:g}", {"bursts": (burst,)}))
    noise = {"position_noise_m": 0.01, "rotation_noise_deg": 2.0}
    rows += [Condition("noise-1cm-2deg", noise), Condition("jitter-10ms", {"jitter_ms": 10.0})]
    return tuple(rows)


def parse_conditions(text: str) -> list[Condition]:
    """`all`, or condition names separated by commas (table order kept, duplicates dropped)."""
    known = {c.name: c for c in all_conditions()}
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["all"]:
        return list(known.values())
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ValueError(f"unknown conditions {unknown or [text]}; known: all, {', '.join(known)}")
    return [c for c in known.values() if c.name in names]


def find_clips(
    names: list[str], dirs: tuple[Path, ...] = CLIP_DIRS
) -> tuple[dict[str, Path], dict[str, str]]:
    """name → mocap file (the first folder holding it) and name → why it is skipped. A name that
    is a file path is taken as it is."""
    from model.data.readers import find_mocap_files

    found: dict[str, Path] = {}
    skipped: dict[str, str] = {}
    by_name: dict[str, Path] = {}
    for d in (d for d in dirs if d.is_dir()):
        for f in find_mocap_files([d]):
            by_name.setdefault(f.name.split(".")[0], f)
    for name in names:
        path = Path(name)
        if path.is_file():
            found[path.name.split(".")[0]] = path
        elif name in by_name:
            found[name] = by_name[name]
        else:
            skipped[name] = f"not found under {', '.join(str(d) for d in dirs)}"
    return found, skipped


# --- pairing --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Track:
    """One role's samples as the server's assembler placed them: host time (ns) and device time
    (ns), both increasing."""

    host_ns: np.ndarray
    device_ns: np.ndarray


def sample_tracks(samples: list[TrackerSample]) -> dict[Role, Track]:
    """Each sample's place on the host clock as the server's assembler computed it, replayed:
    device time plus the offset estimate updated with that sample (`ClockOffsetEstimator`, the
    assembler's window), kept increasing as the assembler keeps it."""
    est: dict[Role, ClockOffsetEstimator] = {}
    rows: dict[Role, list[tuple[int, int]]] = {}
    for s in samples:
        if s.t_device_us is None:
            continue
        e = est.setdefault(s.role, ClockOffsetEstimator())
        e.update(s.t_device_us, s.t_host_ns)
        t = e.to_host_ns(s.t_device_us)
        row = rows.setdefault(s.role, [])
        if row and t <= row[-1][0]:
            t = row[-1][0] + 1  # as the assembler does: a shrinking offset never reorders
        row.append((t, s.t_device_us * 1000))
    return {
        r: Track(np.array([h for h, _ in v]), np.array([d for _, d in v])) for r, v in rows.items()
    }


def frame_device_ns(f: AssembledFrame, tracks: dict[Role, Track]) -> float:
    """The device time grid frame `f` shows: per OK role, the device time at grid time g between
    the two samples around it (the assembler's interpolation), averaged. With no OK role, g less
    each role's latest offset."""
    ok = [
        r for r, flag in zip(f.roles, f.flags, strict=True) if flag == RoleFlag.OK and r in tracks
    ]
    if ok:
        shown = [np.interp(f.t_grid_ns, tracks[r].host_ns, tracks[r].device_ns) for r in ok]
        return float(np.mean(shown))
    late = []
    for tr in (tracks[r] for r in f.roles if r in tracks):
        i = max(int(np.searchsorted(tr.host_ns, f.t_grid_ns, side="right")) - 1, 0)
        late.append(f.t_grid_ns - (tr.host_ns[i] - tr.device_ns[i]))
    return float(np.mean(late)) if late else float("nan")


def match_frames(published: list[tuple[int, int]], frames: list[AssembledFrame]) -> np.ndarray:
    """For each published (t_capture, t_assembled), in publish order, the index of the assembled
    frame it came from (-1: none): the first with that key after the previous match, as the
    published frames are valid frames in their order."""
    where: dict[tuple[int, int], list[int]] = {}
    for i, f in enumerate(frames):
        where.setdefault((f.t_capture_ns, f.t_assembled_ns), []).append(i)
    out = np.full(len(published), -1, dtype=np.int64)
    j = 0
    for i, key in enumerate(published):
        found = where.get(key, [])
        at = bisect.bisect_left(found, j)
        if at < len(found):
            out[i] = j = found[at]
            j += 1
    return out


def nearest_index(sorted_t: np.ndarray, t: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(sorted_t, t), 1, len(sorted_t) - 1)
    return np.where(np.abs(t - sorted_t[i - 1]) <= np.abs(sorted_t[i] - t), i - 1, i)


# --- figures --------------------------------------------------------------------------------------


def step_excess(k: np.ndarray, joints: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per pair of successive frames, the largest (published step − ground-truth step) over
    joints, in mm."""
    pub = np.linalg.norm(np.diff(joints, axis=0), axis=-1)
    gt = np.linalg.norm(np.diff(truth, axis=0), axis=-1)
    return np.asarray((pub - gt).max(axis=1) * MM) if len(k) > 1 else np.zeros(0)


def excess_steps(
    k: np.ndarray, joints: np.ndarray, truth: np.ndarray
) -> tuple[float | None, float | None]:
    """The largest step excess (mm) between frames of consecutive grid indices `k`, and between
    frames with unpublished grid points between them."""
    excess, dk = step_excess(k, joints, truth), np.diff(k)
    cons, gaps = excess[dk == 1], excess[dk > 1]
    return (
        round(float(cons.max()), 1) if len(cons) else None,
        round(float(gaps.max()), 1) if len(gaps) else None,
    )


def spans(t: np.ndarray, period: float) -> list[list[float]]:
    """Sorted times grouped into [first, last] runs of successive samples `period` apart."""
    out: list[list[float]] = []
    for x in np.sort(t).tolist():
        if out and x - out[-1][1] <= 1.5 * period:
            out[-1][1] = x
        else:
            out.append([x, x])
    return [[round(a, 3), round(b, 3)] for a, b in out]


def head_lag_ms(
    t_ns: np.ndarray,
    head: np.ndarray,
    truth_t_ns: np.ndarray,
    truth_head: np.ndarray,
    *,
    search_ms: float = LAG_SEARCH_MS,
    step_ms: float = LAG_STEP_MS,
) -> float | None:
    """The shift τ (ms) minimising mean |head(t) − truth_head(t − τ)|, truth interpolated."""
    span = search_ms * 1e6
    use = (t_ns - span >= truth_t_ns[0]) & (t_ns + span <= truth_t_ns[-1])
    if use.sum() < 10:
        return None
    t, h = t_ns[use].astype(np.float64), head[use]
    taus = np.arange(-search_ms, search_ms + step_ms / 2, step_ms)
    err = np.array(
        [
            np.linalg.norm(h - _interp(truth_t_ns, truth_head, t - x * 1e6), axis=-1).mean()
            for x in taus
        ]
    )
    i = int(np.argmin(err))
    if 0 < i < len(taus) - 1:  # the parabola through the minimum and its neighbours
        a, b, c = err[i - 1], err[i], err[i + 1]
        curve = a - 2 * b + c
        if curve > 0:
            return round(float(taus[i] + step_ms * (a - c) / (2 * curve)), 2)
    return round(float(taus[i]), 2)


def _interp(t: np.ndarray, v: np.ndarray, at: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(at, t, v[:, d]) for d in range(v.shape[1])], axis=-1)


@dataclass
class Scored:
    """One clip under one condition."""

    clip: str
    frames: int  # published frames scored
    mpjpe_mm: float | None
    lower_pe_mm: float | None
    tracked_mm: float | None  # head and wrists: small when the pairing holds
    hit: int
    gt_frames: int
    step_mm: float | None
    step_gaps_mm: float | None
    lag_ms: float | None
    latency_ms: np.ndarray
    notes: dict[str, Any] = field(default_factory=dict)

    def describe(self) -> dict[str, Any]:
        return {
            "clip": self.clip,
            "frames_scored": self.frames,
            "mpjpe_mm": _round(self.mpjpe_mm),
            "lower_pe_mm": _round(self.lower_pe_mm),
            "tracked_joints_mm": _round(self.tracked_mm),
            "published_share": round(self.hit / max(self.gt_frames, 1), 4),
            "ground_truth_frames": self.gt_frames,
            "max_excess_step_mm": _max([self.step_mm, self.step_gaps_mm]),
            "max_excess_step_consecutive_mm": self.step_mm,
            "max_excess_step_across_gaps_mm": self.step_gaps_mm,
            "lag_ms": self.lag_ms,
            "capture_to_publish_p50_ms": _p50(self.latency_ms),
            **self.notes,
        }


def position_errors(joints: np.ndarray, gt: np.ndarray) -> tuple[float | None, ...]:
    """MPJPE, Lower PE and the tracked joints' error (mm), as `model.metrics` defines them."""
    if not len(joints):
        return None, None, None
    return (
        joint_position_error_mm(joints, gt),
        joint_position_error_mm(joints, gt, LOWER_JOINTS),
        joint_position_error_mm(joints, gt, TRACKER_JOINTS),
    )


@dataclass(frozen=True)
class PairedFrames:
    """The published frames that show a moment of the ground truth, in publish order."""

    k: np.ndarray  # grid index
    pose_ns: np.ndarray  # the moment shown, on the ground truth's clock
    joints: np.ndarray  # (n, 22, 3) published
    truth: np.ndarray  # (n, 22, 3) ground truth at that moment
    unpaired: int  # published frames without an assembled frame
    outside: int  # paired ones showing no moment within the clip (not in the arrays above)
    near_ns: np.ndarray  # the moments of all paired frames, for the published share


def pair(log: FrameLog, server_rec: Recording, truth: Truth) -> PairedFrames:
    """Published frame → assembled frame → grid time → device time → ground-truth moment."""
    frames = server_rec.frames
    capture, assembled = log.column("t_capture_ns").tolist(), log.column("t_assembled_ns").tolist()
    which = match_frames(list(zip(capture, assembled, strict=True)), frames)
    tracks = sample_tracks(server_rec.samples)
    paired = which >= 0
    k = np.array([frames[j].index for j in which[paired]], dtype=np.int64)
    dev = np.array([frame_device_ns(frames[j], tracks) for j in which[paired]])
    pose_ns = dev + truth.pose_offset_ns
    joints = log.joint_array()[paired]
    gt, inside = truth.joints_at(pose_ns)
    ok = inside & np.isfinite(joints).all(axis=(1, 2))
    unpaired, outside = int((~paired).sum()), int(len(ok) - ok.sum())
    near = pose_ns[np.isfinite(pose_ns)]
    return PairedFrames(k[ok], pose_ns[ok], joints[ok], gt[ok], unpaired, outside, near)


def score(clip: str, log: FrameLog, server_rec: Recording, truth: Truth) -> Scored:
    """The figures of one session: its WebSocket frames against the ground truth."""
    p = pair(log, server_rec, truth)
    nearest = nearest_index(truth.pose_ns, p.near_ns) if len(p.near_ns) else np.zeros(0, dtype=int)
    close = np.abs(truth.pose_ns[nearest] - p.near_ns) <= HALF_FRAME_NS
    hit = set(nearest[close].tolist())
    step, step_gaps = excess_steps(p.k, p.joints, p.truth)
    lag = head_lag_ms(
        p.pose_ns, p.joints[:, HEAD], truth.pose_ns.astype(np.float64), truth.joints[:, HEAD]
    )
    mpjpe, lower, tracked = position_errors(p.joints, p.truth)
    return Scored(
        clip=clip,
        frames=len(p.k),
        mpjpe_mm=mpjpe,
        lower_pe_mm=lower,
        tracked_mm=tracked,
        hit=len(hit),
        gt_frames=len(truth.pose_ns),
        step_mm=step,
        step_gaps_mm=step_gaps,
        lag_ms=lag,
        latency_ms=(log.column("t_publish_ns") - log.column("t_capture_ns")) / 1e6,
        notes=_notes(log, p, truth, hit),
    )


def _notes(log: FrameLog, p: PairedFrames, truth: Truth, hit: set[int]) -> dict[str, Any]:
    """What explains the figures: where the largest step and the unpublished frames are (clip
    seconds from the ground truth's first frame), flags, the pairing's leftovers, stages."""
    clip_s = (p.pose_ns - truth.pose_ns[0]) / NS
    excess = step_excess(p.k, p.joints, p.truth)
    missed = np.array([i for i in range(len(truth.pose_ns)) if i not in hit], dtype=np.int64)
    flags = log.column("flags")
    return {
        "max_excess_step_at_s": round(float(clip_s[excess.argmax() + 1]), 3)
        if len(excess)
        else None,
        "gaps_between_published_frames": int((np.diff(p.k) > 1).sum()),
        "unpublished_spans_s": spans(
            (truth.pose_ns[missed] - truth.pose_ns[0]) / NS, 2 * HALF_FRAME_NS / NS
        ),
        "frames_published": len(log.rows),
        "frames_unpaired": p.unpaired,
        "frames_outside_truth": p.outside,
        "frames_held": int(((flags & int(FrameFlag.HELD)) != 0).sum()),
        "frames_resumed": int(((flags & int(FrameFlag.RESUMED)) != 0).sum()),  # restarts
        "latency_p50_ms": {
            stage: _p50((log.column(b) - log.column(a)) / 1e6) for stage, (a, b) in STAGES.items()
        },
    }


def summarize(cond: Condition, scored: list[Scored]) -> dict[str, Any]:
    """One table row: errors pooled over the clips' frames, steps the largest, lag the mean."""
    steps = [s.step_mm for s in scored if s.step_mm is not None]
    gaps = [s.step_gaps_mm for s in scored if s.step_gaps_mm is not None]
    lags = [s.lag_ms for s in scored if s.lag_ms is not None]
    gt = sum(s.gt_frames for s in scored)
    latency = np.concatenate([s.latency_ms for s in scored]) if scored else np.zeros(0)
    return {
        "condition": cond.name,
        "converter": cond.describe(),
        "clips_run": len(scored),
        "mpjpe_mm": _pooled(scored, "mpjpe_mm"),
        "lower_pe_mm": _pooled(scored, "lower_pe_mm"),
        "published_share": round(sum(s.hit for s in scored) / gt, 4) if gt else None,
        "max_excess_step_mm": _max(steps + gaps),
        "max_excess_step_consecutive_mm": _max(steps),
        "max_excess_step_across_gaps_mm": _max(gaps),
        "lag_ms": round(float(np.mean(lags)), 2) if lags else None,
        "capture_to_publish_p50_ms": _p50(latency),
        "clips": [s.describe() for s in scored],
    }


def _pooled(scored: list[Scored], key: str) -> float | None:
    """A per-frame mean over every clip's frames: the clips' means weighted by their frames."""
    parts = [(s.frames, getattr(s, key)) for s in scored if getattr(s, key) is not None]
    n = sum(f for f, _ in parts)
    return round(sum(f * v for f, v in parts) / n, 2) if n else None


def markdown_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "condition",
        "MPJPE (mm)",
        "Lower PE (mm)",
        "published",
        "max excess step (mm)",
        "lag (ms)",
        "t_capture→t_publish p50 (ms)",
    )
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        share = r["published_share"]
        cells = (
            r["condition"],
            _cell(r["mpjpe_mm"]),
            _cell(r["lower_pe_mm"]),
            "–" if share is None else f"{100 * share:.1f} %",
            _cell(r["max_excess_step_mm"]),
            _cell(r["lag_ms"]),
            _cell(r["capture_to_publish_p50_ms"]),
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(x: float | None) -> str:
    return "–" if x is None else f"{x:.1f}"


def _max(xs: Sequence[float | None]) -> float | None:
    vals = [x for x in xs if x is not None]
    return max(vals) if vals else None


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 2)


def _p50(x: np.ndarray) -> float | None:
    return round(float(np.median(x)), 2) if len(x) else None


# --- one session ----------------------------------------------------------------------------------


@dataclass
class SessionLog:
    frames: FrameLog
    info: dict[str, Any]
    recording: Path | None
    states: list[str]


async def run_session(
    rest: RestClient, source: str, name: str, recordings: Path, timeout_s: float
) -> SessionLog:
    """Create the session (recording itself), read its stream from seq 0 until it has ended and
    every published frame has arrived, then delete it (which finishes the recording)."""
    body = {"source": source, "record": True, "name": name}
    created = await asyncio.to_thread(rest.create_session, body)
    sid = created["id"]
    log = FrameLog()
    reader = asyncio.create_task(subscribe(rest.ws_url(sid), log, from_start=True))
    states: list[str] = []
    info: dict[str, Any] = created
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            info = await asyncio.to_thread(rest.session, sid)
            if not states or states[-1] != info["state"]:
                states.append(info["state"])
            done = info["state"] in ("ended", "failed", "closed")
            if done and len(log.rows) >= info["frames"]["published"]:
                break
            await asyncio.sleep(0.1)
    finally:
        with contextlib.suppress(ServiceError, OSError):
            await asyncio.to_thread(rest.delete_session, sid)
        with contextlib.suppress(asyncio.CancelledError, TimeoutError):
            await asyncio.wait_for(reader, 10.0)
    rec = (created.get("recording") or {}).get("name")
    return SessionLog(log, info, recordings / rec if rec else None, states)


# --- the run --------------------------------------------------------------------------------------


def _run(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    from model.data.readers import read_mocap
    from model.data.retarget import retarget

    clips, skipped = find_clips(args.clips)
    for name, why in skipped.items():
        _log(f"skipping clip {name}: {why}")
    if not clips:
        raise SystemExit("tracking_loss: none of the clips was found (see above)")
    motion = {name: retarget(read_mocap(path)) for name, path in clips.items()}
    rows: list[dict[str, Any]] = []
    _log(f"starting the server ({args.checkpoint})")
    spec = ServerSpec("tracking_loss", REPO)
    with Server(spec, checkpoint=args.checkpoint, data_dir=tmp, log=tmp / "server.log") as srv:
        status = srv.status()
        for cond in args.conditions:
            runs = [
                _clip_run(srv, cond, name, clip, clips[name], args.seed, tmp)
                for name, clip in motion.items()
            ]
            row = summarize(cond, [r for r in runs if isinstance(r, Scored)])
            row["failed_runs"] = [r for r in runs if isinstance(r, str)]
            rows.append(row)
    return {
        "settings": {
            "seed": args.seed,
            "clips": {n: str(p) for n, p in clips.items()},
            "conditions": [c.name for c in args.conditions],
            "server": "defaults (scene, sampler, hold/lost timeouts); one session at a time",
            "source": "replay+hid:FILE (played once, no pacing jitter)",
            "checkpoint": str(args.checkpoint),
        },
        "model": status.get("model"),
        "untrained": status.get("untrained"),
        "skipped_clips": skipped,
        "rules": RULES,
        "rows": rows,
    }


def _clip_run(
    srv: Server, cond: Condition, name: str, clip: SmplClip, file: Path, seed: int, tmp: Path
) -> Scored | str:
    """Convert, play, score: the figures, or why there are none."""
    from replay.convert import write_recording
    from replay.reader import read_recording

    inp = tmp / "inputs" / f"{name}-{cond.name}.mcap"
    inp.parent.mkdir(exist_ok=True)
    write_recording(clip, inp, cond.options(seed), source=file.name, version="bench")
    truth = load_truth(inp)
    t0 = time.monotonic()
    timeout_s = (clip.num_frames - 1) / clip.fps + 60
    source = f"replay+hid:{inp}"
    try:
        run = asyncio.run(
            run_session(srv.rest, source, f"tl-{cond.name}", tmp / "recordings", timeout_s)
        )
    except (ServiceError, OSError) as exc:  # e.g. 503: admission refused it on a busy machine
        why = f"{cond.name} {name}: {exc}"
        _log(why)
        return why
    if truth is None or run.recording is None or not run.recording.is_file():
        why = f"{cond.name} {name}: no ground truth or no server recording"
        _log(why)
        return why
    s = score(name, run.frames, read_recording(run.recording), truth)
    s.notes.update(
        states=run.states, final_reason=run.info.get("reason"), stream_closed=run.frames.closed
    )
    d = s.describe()
    _log(
        f"{cond.name} {name}: {time.monotonic() - t0:.1f} s, states {run.states}, "
        f"MPJPE {d['mpjpe_mm']} mm, published {d['published_share']:.1%}, "
        f"step {d['max_excess_step_mm']} mm"
    )
    return s


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--clips",
        type=_names,
        default=list(CLIPS),
        help=f"clip names (or mocap files), comma-separated; default {','.join(CLIPS)}",
    )
    p.add_argument(
        "--conditions",
        type=_conditions,
        default=list(all_conditions()),
        help="condition names, comma-separated, or all (default): "
        + ", ".join(c.name for c in all_conditions()),
    )
    p.add_argument("--seed", type=int, default=1, help="converter seed (default 1)")
    p.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "s2fusion.pt")
    p.add_argument("--out", type=Path, default=None, help="write the JSON here (else stdout)")
    p.add_argument("--keep", action="store_true", help="keep the temporary folder")
    return p


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError("name at least one clip")
    return names


def _conditions(text: str) -> list[Condition]:
    try:
        return parse_conditions(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not args.checkpoint.is_file():
        raise SystemExit(f"--checkpoint: no file at {args.checkpoint}")
    head = {
        "bench": "tracking_loss",
        "command": " ".join(["bench/tracking_loss.py", *(sys.argv[1:] if argv is None else argv)]),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu_count": os.cpu_count(),
        "loadavg_before": [round(x, 2) for x in os.getloadavg()],
    }
    t_run = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="s2bench-tracking-loss-"))
    try:
        result = head | _run(args, tmp)
    finally:
        if args.keep:
            _log(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    result.update(
        duration_s=round(time.monotonic() - t_run, 1),
        loadavg_after=[round(x, 2) for x in os.getloadavg()],
    )
    result["table"] = markdown_table(result["rows"])
    emit(result, args.out, _log)
    print(result["table"], file=sys.stdout if args.out else sys.stderr)
    return 0


def _log(msg: str) -> None:
    print(f"[tracking_loss] {msg}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    import urllib.request

    urllib.request.getproxies = dict  # loopback only: never consult proxy settings
    sys.exit(main())
