"""Figures of one bench/latency.py level (latency, drops, strides, CPU, states) and the accuracy of
its streams: MPJPE against each input's ground truth and the distance to a reference stream of
the same input, frames paired by the moment of the input they show (`bench.latency_pairing`)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.latency_inputs import Truth
from bench.latency_level import LevelRun, SessionRun
from bench.latency_pairing import Passes, Probe, device_time_at, grid_index, grid_time, read_probe
from model.skeleton import TRACKER_JOINTS
from service.wire import FrameFlag

NS = 1_000_000_000
TRACKED = list(TRACKER_JOINTS)  # head and wrists, what the trackers give: a check of the pairing
NOT_COUNTERS = {"last_seq"}  # numbers in the session object's `frames` that do not count up
MAX_OFFSET_MOVE_MS = 5.0  # a probe whose clock offset moves more pairs nothing
MAX_GRID_WRONG = 0.05  # … nor one whose frames get the wrong grid point this often
STAGES = {  # name → (from, to) frame timestamps
    "assemble": ("t_capture_ns", "t_assembled_ns"),
    "queue": ("t_assembled_ns", "t_model_start_ns"),
    "model": ("t_model_start_ns", "t_model_end_ns"),
    "publish": ("t_model_end_ns", "t_publish_ns"),
    "end_to_end_publish": ("t_capture_ns", "t_publish_ns"),
    "end_to_end_receive": ("t_capture_ns", "t_receive_ns"),
}


@dataclass(frozen=True)
class Paired:
    """One stream's frames that show a known moment of its input, past the cold start."""

    input: str
    session: int
    pass_index: np.ndarray
    device_ns: np.ndarray  # the recording's own device time the frame shows
    joints: np.ndarray  # (n, 22, 3) world positions
    truth: Truth | None
    pose_ns: np.ndarray | None  # the moment on the ground truth's clock (None: no truth)


def stats(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None}
    p = np.percentile(values, [50, 90, 99, 100])
    return {k: round(float(v), 2) for k, v in zip(("p50", "p90", "p99", "max"), p, strict=True)}


def level_figures(
    run: LevelRun, *, fps: int, window: int, recordings: Path
) -> tuple[dict[str, Any], list[Paired]]:
    """The level's figures, and each stream's paired frames (for `accuracy`)."""
    if run.start is None or run.end is None:
        raise ValueError(f"level {run.label} ended before it was measured")
    t0, t1 = run.start.t_ns, run.end.t_ns
    per_session: list[dict[str, Any]] = []
    paired: list[Paired] = []
    for s in run.sessions:
        recv = s.frames.column("t_receive_ns")
        fig, p = _session(
            s, (recv >= t0) & (recv <= t1), fps=fps, window=window, recordings=recordings,
            span=(t0, t1),
        )  # fmt: skip
        per_session.append(fig)
        if p is not None:
            paired.append(p)
    fps_each = [f["frames_per_s"] for f in per_session]
    figures: dict[str, Any] = {
        "label": run.label,
        "sessions_requested": run.requested,
        "sessions_ran": len(run.sessions),
        "refused_503": run.refused_503,
        "create_errors": run.create_errors,
        "create_ms_max": round(max((s.create_ms for s in run.sessions), default=0.0), 1),
        "sampler_requested": run.sampler,
        "sampler": (run.sessions[0].info_start.get("sampler") if run.sessions else None),
        "measured_s": round(run.measured_s, 2),
        "loadavg_before": [round(x, 2) for x in run.loadavg_before],
        "loadavg_after": [round(x, 2) for x in run.loadavg_after],
        "latency_ms": _latency(run.sessions, t0, t1),
        "frames_per_s_per_session": {
            "min": min(fps_each, default=None),
            "mean": round(float(np.mean(fps_each)), 2) if fps_each else None,
        },
        **_drops_and_strides(run, per_session),
        "cpu": _cpu(run),
        "states": {
            "final": sorted(str(s.info_end.get("state")) for s in run.sessions),
            "events_measured": _merge_counts(f["state_events_measured"] for f in per_session),
            "events_all": _merge_counts(f["state_events"] for f in per_session),
            "sampled_not_live": sum(f["sampled_not_live"] for f in per_session),
        },
        "sessions": per_session,
    }
    return figures, paired


def _latency(sessions: list[SessionRun], t0: int, t1: int) -> dict[str, dict[str, float | None]]:
    """Per stage, over every frame received while measured."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in STAGES}
    for s in sessions:
        log = s.frames
        recv = log.column("t_receive_ns")
        m = (recv >= t0) & (recv <= t1)
        for name, (a, b) in STAGES.items():
            parts[name].append(((log.column(b) - log.column(a)) / 1e6)[m])
    return {k: stats(np.concatenate(v) if v else np.zeros(0)) for k, v in parts.items()}


def _drops_and_strides(run: LevelRun, per_session: list[dict[str, Any]]) -> dict[str, Any]:
    counters = _counter_deltas(run.sessions)
    by_stride = _merge_counts(f["frames_by_stride"] for f in per_session)
    return {
        "dropped": {
            "model_backlog": counters.get("dropped_backlog"),
            "subscriber_queues": sum(f["subscriber_queue_drops"] for f in per_session),
            "seq_gaps_seen_by_clients": sum(f["seq_gaps"] for f in per_session),
            "assembler_samples": counters.get("assembler_dropped"),
            "invalid_frames": counters.get("invalid"),
            "grid_frames_missing_in_streams": sum(f["grid_frames_missing"] for f in per_session),
            "held_frames": sum(f["held_frames"] for f in per_session),
        },
        "session_counters_delta": counters,
        "stride": {
            "frames_by_stride": dict(sorted(by_stride.items(), key=lambda kv: int(kv[0]))),
            "frames_flagged_adaptive": sum(f["adaptive_frames"] for f in per_session),
            "stride_effective_samples": _merge_counts(f["stride_effective"] for f in per_session),
            "stride_gauge_samples": _gauge_counts(run),
        },
    }


def _session(
    s: SessionRun,
    measured: np.ndarray,
    *,
    fps: int,
    window: int,
    recordings: Path,
    span: tuple[int, int],
) -> tuple[dict[str, Any], Paired | None]:
    seconds = (span[1] - span[0]) / NS
    log = s.frames
    seq, flags = log.column("seq"), log.column("flags")
    held = (flags & int(FrameFlag.HELD)) != 0
    seq_m = seq[measured]
    fig: dict[str, Any] = {
        "session": s.index,
        "id": s.session_id,
        "input": s.input.name,
        "seed": s.seed,
        "create_ms": round(s.create_ms, 1),
        "frames": int(measured.sum()),
        "frames_per_s": round(float(measured.sum()) / seconds, 2) if seconds else 0.0,
        "seq_gaps": int(np.sum(np.diff(seq_m) - 1)) if len(seq_m) > 1 else 0,
        "subscriber_queue_drops": sum(
            int(x.get("dropped", 0)) for x in s.info_end.get("subscriber_stats", [])
        ),
        "held_frames": int(held[measured].sum()),
        "adaptive_frames": int(((flags & int(FrameFlag.ADAPTIVE_STRIDE)) != 0)[measured].sum()),
        "frames_by_stride": _count(log.column("stride")[measured].tolist()),
        "stride_effective": _count(x.get("sampler", {}).get("stride_effective") for x in s.samples),
        "state_events": _count(e.get("state") for _, e in log.events if e.get("type") == "status"),
        "state_events_measured": _count(
            e.get("state")
            for t, e in log.events
            if e.get("type") == "status" and span[0] <= t <= span[1]
        ),
        "sampled_not_live": sum(x.get("state") != "live" for x in s.samples),
        "stream_closed": log.closed,
        "grid_frames_missing": 0,
    }
    keep = ~held  # a held frame's t_capture does not bound its grid time: it is not paired
    if keep.sum() < 2:
        fig["pairing"] = {"used": False, "why_not": "fewer than two frames that are not held"}
        return fig, None
    k = grid_index(log.column("t_capture_ns")[keep], fps)
    at = np.flatnonzero(keep & measured)
    if len(at) > 1:  # grid points between the first and last measured frames, minus frames seen
        first, last = np.searchsorted(np.flatnonzero(keep), at[[0, -1]])
        fig["grid_frames_missing"] = int(k[last] - k[first] + 1 - (at[-1] - at[0] + 1))
    probe = _probe(s, recordings, fps, fig)
    if probe is None:
        return fig, None
    why_not = _unreliable(probe)
    if why_not:
        fig["pairing"] = {"used": False, "why_not": why_not, "probe": probe.describe()}
        return fig, None
    passes = Passes.of(s.input.path)
    pass_i, own, inside = passes.locate(device_time_at(grid_time(k, fps), probe))
    warm = _past_cold_start(own - passes.first_device_ns, pass_i, k, flags[keep], window, fps)
    joints = log.joint_array()[keep]
    ok = measured[keep] & inside & warm & np.isfinite(joints).all(axis=(1, 2))
    fig["pairing"] = {
        "used": True,
        "probe": probe.describe(),
        "frames_paired": int(ok.sum()),
        "frames_between_passes": int((measured[keep] & ~inside).sum()),
    }
    truth = s.input.truth
    pose = None if truth is None else own[ok] + truth.pose_offset_ns
    return fig, Paired(s.input.name, s.index, pass_i[ok], own[ok], joints[ok], truth, pose)


def _unreliable(probe: Probe) -> str | None:
    """Why a probe cannot pair its session's frames, or None."""
    if probe.halves_disagree_ms > MAX_OFFSET_MOVE_MS:
        return (
            f"the server's clock offset moved {probe.halves_disagree_ms:.1f} ms within the probe "
            "(receive delays that long make the mapping of its frames uncertain)"
        )
    if probe.grid_wrong > MAX_GRID_WRONG * max(probe.grid_checked, 1):
        return f"{probe.grid_wrong} of {probe.grid_checked} probe frames got the wrong grid point"
    return None


def _probe(s: SessionRun, recordings: Path, fps: int, fig: dict[str, Any]) -> Probe | None:
    if s.probe is None:
        fig["pairing"] = {"used": False, "why_not": s.probe_error or "no probe recording"}
        return None
    try:
        return read_probe(recordings / s.probe, fps)
    except (OSError, ValueError) as exc:
        fig["pairing"] = {"used": False, "why_not": f"probe {s.probe}: {exc}"}
        return None


def _past_cold_start(
    since_start_ns: np.ndarray,
    pass_i: np.ndarray,
    k: np.ndarray,
    flags: np.ndarray,
    window: int,
    fps: int,
) -> np.ndarray:
    """Frames past the stream's first window: the session's, and after each restart (RESUMED)."""
    warm = (pass_i > 0) | (since_start_ns >= window * NS / fps)
    for kr in k[(flags & int(FrameFlag.RESUMED)) != 0]:
        warm &= ~((k >= kr) & (k < kr + window))
    return np.asarray(warm)


def _counter_deltas(sessions: list[SessionRun]) -> dict[str, int]:
    """Summed over sessions: how much each numeric `frames` counter grew while measured."""
    out: dict[str, int] = {}
    for s in sessions:
        a, b = s.info_start.get("frames", {}), s.info_end.get("frames", {})
        for key, v in b.items():
            if key in NOT_COUNTERS or isinstance(v, bool) or not isinstance(a.get(key), int):
                continue
            if isinstance(v, int):
                out[key] = out.get(key, 0) + v - a[key]
    return out


def _count(values: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        if v is not None:
            out[str(v)] = out.get(str(v), 0) + 1
    return out


def _merge_counts(parts: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for part in parts:
        for k, v in part.items():
            out[k] = out.get(k, 0) + v
    return out


def _gauge_counts(run: LevelRun) -> dict[str, int]:
    ids = {s.session_id for s in run.sessions}
    return _count(v for g in run.gauge for sid, v in g.items() if sid in ids)


def _cpu(run: LevelRun) -> dict[str, Any]:
    a, b = run.start, run.end
    assert a is not None and b is not None
    wall = run.measured_s
    deltas = [
        (name, cpu - a.threads.get(tid, (name, 0.0))[1]) for tid, (name, cpu) in b.threads.items()
    ]
    workers = [d for name, d in deltas if name.startswith("model-worker")]
    busy: float | None = None
    with contextlib.suppress(KeyError, TypeError):
        busy = round((b.status["worker"]["busy_s"] - a.status["worker"]["busy_s"]) / wall, 3)
    return {
        "server_cores": round((b.cpu_s - a.cpu_s) / wall, 2),
        "model_worker_threads": len(workers),
        "model_worker_cores": round(sum(workers) / wall, 2) if workers else None,
        "busiest_threads": [
            {"name": name, "cores": round(d / wall, 2)}
            for name, d in sorted(deltas, key=lambda nd: -nd[1])[:4]
        ],
        "worker_busy_share": busy,
    }


def accuracy(streams: list[Paired], references: dict[str, Paired], fps: int) -> dict[str, Any]:
    """MPJPE (mm, 22 joints) of the streams against their inputs' ground truth; against the
    reference stream of the same input: both MPJPEs over the moments both have, ΔMPJPE (%), and
    the mean joint distance between each stream and the reference at the same moment."""
    rows: list[dict[str, Any]] = []
    tracked: list[np.ndarray] = []
    err: list[np.ndarray] = []
    same: list[np.ndarray] = []
    ref_same: list[np.ndarray] = []
    to_ref: list[np.ndarray] = []
    for p in streams:
        row: dict[str, Any] = {"session": p.session, "input": p.input, "frames": len(p.joints)}
        ref = references.get(p.input)
        if ref is not None:
            ref_j, has_ref = _reference_at(ref, p.pass_index, p.device_ns, fps)
        else:
            ref_j, has_ref = np.full_like(p.joints, np.nan), np.zeros(len(p.joints), dtype=bool)
        if has_ref.any():
            to_ref.append(_mm(p.joints, ref_j)[has_ref])
            row["to_reference_mm"] = _mean(to_ref[-1])
        if p.truth is not None and p.pose_ns is not None:
            truth_j, inside = p.truth.joints_at(p.pose_ns)
            e = _mm(p.joints, truth_j)
            err.append(e[inside])
            row["mpjpe_mm"] = _mean(err[-1])
            tracked.append(_mm(p.joints[:, TRACKED], truth_j[:, TRACKED])[inside])
            row["tracked_joints_mm"] = _mean(tracked[-1])
            both = inside & has_ref
            if both.any():
                same.append(e[both])
                ref_same.append(_mm(ref_j, truth_j)[both])
                row["reference_mpjpe_mm"] = _mean(ref_same[-1])
                row["delta_mpjpe_pct"] = _pct(same[-1], ref_same[-1])
        rows.append(row)
    e_all, s_all, r_all = (np.concatenate(x) if x else np.zeros(0) for x in (err, same, ref_same))
    return {
        "sessions_paired": len(streams),
        "frames_paired": len(e_all),
        "mpjpe_mm": _mean(e_all),
        "tracked_joints_mm": _mean(np.concatenate(tracked) if tracked else np.zeros(0)),
        "frames_with_reference": len(s_all),
        "mpjpe_mm_same_moments": _mean(s_all),
        "reference_mpjpe_mm": _mean(r_all),
        "delta_mpjpe_pct": _pct(s_all, r_all),
        "to_reference_mm": _mean(np.concatenate(to_ref) if to_ref else np.zeros(0)),
        "sessions": rows,
    }


def _mean(x: np.ndarray) -> float | None:
    return round(float(np.mean(x)), 2) if len(x) else None


def _pct(x: np.ndarray, ref: np.ndarray) -> float | None:
    if not len(x) or not len(ref):
        return None
    return round(100.0 * (float(np.mean(x)) / float(np.mean(ref)) - 1.0), 2)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.asarray(np.linalg.norm(a - b, axis=-1).mean(axis=-1) * 1000.0)


def _reference_at(
    ref: Paired, pass_index: np.ndarray, device_ns: np.ndarray, fps: int
) -> tuple[np.ndarray, np.ndarray]:
    """The reference's joints at each (pass, device time), interpolated between two consecutive
    reference frames, from the same pass if it has them, else from the nearest pass that does."""
    n = len(device_ns)
    out = np.full((n, 22, 3), np.nan)
    best = np.full(n, np.iinfo(np.int64).max)
    gap = 1.5 * NS / fps
    for rp in np.unique(ref.pass_index):
        sel = ref.pass_index == rp
        t, j = ref.device_ns[sel], ref.joints[sel]
        if len(t) < 2:
            continue
        i = np.clip(np.searchsorted(t, device_ns, side="right") - 1, 0, len(t) - 2)
        ok = (device_ns >= t[i]) & (device_ns <= t[i + 1]) & (t[i + 1] - t[i] <= gap)
        dist = np.abs(pass_index - rp)
        take = ok & (dist < best)
        a = ((device_ns - t[i]) / np.maximum(t[i + 1] - t[i], 1))[:, None, None]
        out[take] = ((1 - a) * j[i] + a * j[i + 1])[take]
        best[take] = dist[take]
    return out, best < np.iinfo(np.int64).max
