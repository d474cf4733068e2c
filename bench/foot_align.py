"""Foot alignment (`model.foot_align`): its cost per published frame, and what each of its methods
does to a checkpoint's published poses on mocap clips.

Cost: one window's post-step as the sampler runs it, `Support.near` (in `prepare`: the scene's
support points around the new frames' heads) plus `align_feet` (in `publish_window`), on a clip's
ground-truth motion lowered by `--sink` metres (so the feet are under the floor and every step of
the method runs) in its evaluation scene (ground plane plus seeded furniture); windows of each of
`--strides` frames (1: the service's default) taken in turn, the contact state carried along.
Medians (and p90) over `--reps` passes of the clip, ms per window and per frame, for the default
(legs and contact hold) and the root-lift method.

Quality (`--quality`): `model.evaluate.evaluate` of the checkpoint on the clips (the streaming
sampler, the evaluation's own scenes), once per variant: the foot alignment off, the root lift
alone, the legs without the contact hold, and the default (legs and hold). Variants other than
on/off swap the function the sampler calls (`model.sampler.align_feet`) for the same one with
other arguments, so inpainting carries each variant's published frames as it would in service.

    .venv/bin/python bench/foot_align.py [--quality] [--clips F ...] [--asf 02.asf]
        [--strides 1 10] [--checkpoint checkpoints/s2fusion.pt] [--out PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the repository's packages first
    sys.path.insert(0, str(REPO))

from model import foot_align  # noqa: E402
from model.evaluate import clip_scene, load_ground_truth  # noqa: E402
from model.skeleton import forward_kinematics_np, load_body  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "mocap"
BANDAI = DATA / "bandai-namco-1" / "bvh"
CLIPS = (
    DATA / "cmu-02" / "02_01.amc.gz",
    BANDAI / "dataset-1_walk_sad_001.bvh.gz",
    BANDAI / "dataset-1_dash_active_001.bvh.gz",
    BANDAI / "dataset-1_bow_active_001.bvh.gz",
    DATA / "bandai-namco-2" / "bvh" / "dataset-2_raise-up-both-hands_elderly_027.bvh.gz",
)  # CMU 02_01 and validation clips of the shipped checkpoint (its data.val_clips)
ASF = DATA / "cmu-02" / "02.asf"
# name: (align_feet on, align_feet arguments)
VARIANTS: dict[str, tuple[bool, dict[str, Any]]] = {
    "off": (False, {}),
    "root-lift": (True, {"method": "root"}),
    "legs-no-hold": (True, {"method": "legs", "hold": False}),
    "legs+hold (default)": (True, {}),
}
METRICS = ("mpjpe_mm", "lower_pe_mm", "root_pe_mm", "hand_pe_mm", "fs_mm", "penetration_pct")


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _stats(ms: list[float]) -> dict[str, float]:
    return {
        "median_ms": round(statistics.median(ms), 4),
        "p90_ms": round(float(np.percentile(ms, 90)), 4),
    }


def _sunk_pose(clip: Path, asf: Path, sink: float) -> tuple[Any, ...]:
    """A clip's ground-truth pose (local, global, joints, root; float32) lowered by `sink`, its
    tracked heads likewise, and its evaluation scene."""
    gt = load_ground_truth(clip, 30.0, asf)
    down = np.array([0.0, sink, 0.0])
    root = gt.joints[:, 0] - down
    glob, joints = forward_kinematics_np(gt.local_rot, root, load_body("neutral").offsets)
    arrays = [a.astype(np.float32) for a in (gt.local_rot, glob, joints, root)]
    heads = (gt.tracker_pos[:, 0] - down).astype(np.float32)
    return (*arrays, heads, clip_scene(gt))


def time_windows(
    clip: Path, asf: Path, strides: list[int], reps: int, sink: float
) -> dict[str, Any]:
    local, glob, joints, root, heads, scene = _sunk_pose(clip, asf, sink)
    out: dict[str, Any] = {"clip": clip.name, "frames": len(joints), "sink_m": sink}
    for stride in strides:
        out[f"stride{stride}"] = _time_stride(local, glob, joints, root, heads, scene, stride, reps)
    return out


def _time_stride(
    local: np.ndarray,
    glob: np.ndarray,
    joints: np.ndarray,
    root: np.ndarray,
    heads: np.ndarray,
    scene: Any,
    stride: int,
    reps: int,
) -> dict[str, Any]:
    n = len(joints)
    out: dict[str, Any] = {}
    methods: tuple[tuple[str, dict[str, Any]], ...] = (
        ("legs+hold", {}),
        ("root-lift", {"method": "root"}),
    )
    for name, kwargs in methods:
        support = foot_align.Support.of(scene)  # once per session
        ground_ms: list[float] = []
        align_ms: list[float] = []
        for _ in range(reps):
            state = None
            for s in range(0, n - stride + 1, stride):
                w = slice(s, s + stride)
                t0 = time.perf_counter()
                ground = support.near(heads[w])
                t1 = time.perf_counter()
                res = foot_align.align_feet(
                    local[w], glob[w], joints[w], root[w], ground, state, **kwargs
                )
                t2 = time.perf_counter()
                state = res.contact
                ground_ms.append((t1 - t0) * 1e3)
                align_ms.append((t2 - t1) * 1e3)
        total = [a + b for a, b in zip(ground_ms, align_ms, strict=True)]
        out[name] = {
            "windows": len(total),
            "support_near": _stats(ground_ms),
            "align_feet": _stats(align_ms),
            "window": _stats(total),
            "per_frame_median_ms": round(statistics.median(total) / stride, 4),
        }
    return out


def quality(clips: list[Path], asf: Path, checkpoint: Path) -> dict[str, Any]:
    from model.checkpoint import load_checkpoint
    from model.evaluate import evaluate

    model, _ = load_checkpoint(checkpoint)
    base = model.sampling
    out: dict[str, Any] = {"checkpoint": str(checkpoint), "clips": [c.name for c in clips]}
    runs: dict[str, Any] = {}
    for name, (on, kwargs) in VARIANTS.items():
        model.sampling = dataclasses.replace(base, align_feet=on)
        patched: Callable[..., Any] = functools.partial(foot_align.align_feet, **kwargs)
        t0 = time.perf_counter()
        with mock.patch("model.sampler.align_feet", patched):
            report, _ = evaluate(model, clips, asf=asf, log=lambda _: None)
        overall = report["overall"]
        per_file = report["per_file"]
        assert isinstance(overall, dict) and isinstance(per_file, dict)
        runs[name] = {
            "overall": {k: round(float(overall[k]), 3) for k in METRICS},
            "per_file": {
                f: {k: round(float(m[k]), 3) for k in METRICS} for f, m in per_file.items()
            },
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print(f"[foot_align] {name}: {runs[name]['overall']}", file=sys.stderr, flush=True)
    model.sampling = base
    out["gt"] = {
        k: round(float(report["overall"][k]), 3)  # type: ignore[index]
        for k in ("gt_fs_mm", "gt_penetration_pct")
    }
    out["variants"] = runs
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clips", type=Path, nargs="+", default=list(CLIPS))
    p.add_argument("--asf", type=Path, default=ASF, help="ASF skeleton for .amc clips")
    p.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "s2fusion.pt")
    p.add_argument(
        "--strides", type=int, nargs="+", default=[1, 10], help="frames per timed window"
    )
    p.add_argument("--reps", type=int, default=5, help="timed passes over the first clip")
    p.add_argument("--sink", type=float, default=0.04, help="m the timed motion is lowered")
    p.add_argument("--quality", action="store_true", help="also evaluate the variants")
    p.add_argument("--out", type=Path, default=None, help="write the JSON here (else stdout)")
    args = p.parse_args(argv)
    missing = [str(c) for c in args.clips if not c.is_file()]
    if missing:
        p.error(f"clips not found: {missing}")
    result: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg_before": _loadavg(),
        "cost": time_windows(args.clips[0], args.asf, args.strides, args.reps, args.sink),
    }
    if args.quality:
        result["quality"] = quality(list(args.clips), args.asf, args.checkpoint)
    result["loadavg_after"] = _loadavg()
    text = json.dumps(result, indent=2)
    if args.out is None:
        print(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
