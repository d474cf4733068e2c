"""Evaluation over mocap files: ground truth → trackers → sampler → metrics (and predictions).

For each readable file (files or folders): read → retarget (30 Hz SMPL-22) → ground-truth
motion; its head/wrist poses are the tracker signal; the model runs through the streaming
sampler (`--mode streaming`: the service's path, publishing every `stride` frames with the
published frames kept by inpainting) or offline (`--mode offline`: the same sampler with
stride = window, one pass per N frames); metrics from `model.metrics.compute_all`.

The evaluation scene is a given scene file (already in the motion's world), or else the capture's
ground plane plus seeded furniture clear of the motion (`scene_synthesis.EVAL_SYNTHESIS`, no yaw,
no vertical offset); `world_offset` lifts motion AND scene together (the ±0.3 m
scene-awareness check: a model that reads the floor from the scene is unaffected).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from model.baseline import Baseline
from model.data.readers import find_mocap_files, read_mocap
from model.data.retarget import retarget
from model.metrics import compute_all
from model.rotations import matrix_to_rot6d
from model.s2fusion import S2Fusion
from model.sampler import run_offline
from model.scene import Scene
from model.scene_synthesis import EVAL_SYNTHESIS, synthesize_scene, with_offset
from model.skeleton import NUM_JOINTS

Mode = Literal["streaming", "offline"]
Log = Callable[[str], None]
# Shown in the printed table, in this order (all keys are written to the JSON).
TABLE_KEYS = (
    "mpjre_deg",
    "mpjpe_mm",
    "mpjve_mm_s",
    "jitter_1e2_m_s3",
    "fs_mm",
    "hand_pe_mm",
    "upper_pe_mm",
    "lower_pe_mm",
    "penetration_pct",
    "seam_jump_mm",
)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class FileResult:
    name: str
    metrics: dict[str, float]
    pred_joints: np.ndarray  # (T, 22, 3) world
    gt_joints: np.ndarray
    pred_rot6d: np.ndarray  # (T, 22, 6) local, joint 0 global
    gt_rot6d: np.ndarray


def evaluate(
    model: S2Fusion | Baseline,
    paths: Sequence[str | Path],
    *,
    mode: Mode = "streaming",
    scene: Scene | None = None,
    world_offset: float = 0.0,
    seed: int = 0,
    asf: str | Path | None = None,
    log: Log = _stderr,
) -> tuple[dict[str, object], list[FileResult]]:
    """Metrics `{"overall": {...}, "per_file": {name: {...}}, ...}` and per-file arrays."""
    if mode not in ("streaming", "offline"):
        raise ValueError(f"unknown mode {mode!r}; expected 'streaming' or 'offline'")
    files = find_mocap_files(paths)
    if not files:
        raise ValueError(f"no mocap files under {[str(p) for p in paths]}")
    results: list[FileResult] = []
    for i, path in enumerate(files, start=1):
        res = evaluate_file(
            model, path, mode=mode, scene=scene, world_offset=world_offset, seed=seed, asf=asf
        )
        log(f"[evaluate] {i}/{len(files)} {path.name}: MPJPE {res.metrics['mpjpe_mm']:.1f} mm")
        results.append(res)
    frames = np.array([len(r.gt_joints) for r in results], dtype=np.float64)
    keys = sorted(set.intersection(*(set(r.metrics) for r in results)))
    overall = {k: float(np.average([r.metrics[k] for r in results], weights=frames)) for k in keys}
    report: dict[str, object] = {
        "overall": overall,
        "per_file": {r.name: r.metrics for r in results},
        "settings": {
            "mode": mode,
            "world_offset_m": world_offset,
            "seed": seed,
            "scene": scene.name if scene is not None else "synthetic (ground plane + furniture)",
            "frames": int(frames.sum()),
            "files": len(results),
            "overall_weighting": "per-file metrics averaged weighted by frame count",
            "mpjre_deg": "geodesic angle; mpjre_agrol_deg is AGRoL's axis-angle variant",
        },
    }
    return report, results


def evaluate_file(
    model: S2Fusion | Baseline,
    path: Path,
    *,
    mode: Mode = "streaming",
    scene: Scene | None = None,
    world_offset: float = 0.0,
    seed: int = 0,
    asf: str | Path | None = None,
) -> FileResult:
    is_amc = path.name.lower().endswith((".amc", ".amc.gz"))
    clip = retarget(read_mocap(path, asf=asf if is_amc else None), target_fps=model.cfg.fps)
    _, joints = clip.fk()
    local = clip.local_matrix
    tpos, tquat = clip.tracker_poses()
    if scene is None:
        synth = synthesize_scene(joints, np.random.default_rng(seed), EVAL_SYNTHESIS)
        file_scene = with_offset(synth, world_offset).scene
    else:
        file_scene = _moved(scene, world_offset)
    lift = np.array([0.0, world_offset, 0.0])
    joints, tpos = joints + lift, tpos + lift
    stride = model.cfg.window if mode == "offline" else None
    out = run_offline(model, tpos, tquat, file_scene, seed=seed, stride=stride)
    if len(out.joints) != len(joints):
        raise ValueError(f"{path}: sampler returned {len(out.joints)} frames for {len(joints)}")
    metrics = compute_all(
        pred_joints=out.joints,
        gt_joints=joints,
        pred_rot=out.local_rot,
        gt_rot=local,
        fps=model.cfg.fps,
        floor_height=file_scene.floor_height,
        signed_distance=_sdf(file_scene),
        seams=out.seams,
    )
    return FileResult(
        name=path.name,
        metrics=metrics,
        pred_joints=out.joints.astype(np.float32),
        gt_joints=joints.astype(np.float32),
        pred_rot6d=_rot6d(out.local_rot),
        gt_rot6d=_rot6d(local),
    )


def _sdf(scene: Scene) -> Callable[[np.ndarray], np.ndarray] | None:
    """The scene's signed distance for the penetration metric (None: floor test only)."""
    if scene.mesh is None:
        return None

    def sdf(q: np.ndarray) -> np.ndarray:
        out = scene.signed_distance(q)
        assert out is not None
        return out

    return sdf


def _rot6d(local: np.ndarray) -> np.ndarray:
    six = matrix_to_rot6d(torch.from_numpy(np.asarray(local, dtype=np.float64)))
    return six.numpy().reshape(len(local), NUM_JOINTS, 6).astype(np.float32)


def _moved(scene: Scene, offset: float) -> Scene:
    if offset == 0.0:
        return scene
    mesh = None if scene.mesh is None else scene.mesh.copy()
    if mesh is not None:
        mesh.apply_translation([0.0, offset, 0.0])
    return Scene(
        points=scene.points + np.array([0.0, offset, 0.0], dtype=np.float32),
        floor_height=scene.floor_height + offset,
        mesh=mesh,
        name=scene.name,
    )


def write_outputs(
    report: dict[str, object],
    results: list[FileResult],
    out: str | Path,
    predictions: str | Path | None = None,
    fps: float = 30.0,
) -> None:
    """The metrics JSON and, optionally, the predictions `.npz` (all files concatenated)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    if predictions is None:
        return
    np.savez_compressed(
        predictions,
        pred_joints=np.concatenate([r.pred_joints for r in results]),
        gt_joints=np.concatenate([r.gt_joints for r in results]),
        pred_rot6d=np.concatenate([r.pred_rot6d for r in results]),
        gt_rot6d=np.concatenate([r.gt_rot6d for r in results]),
        file_id=np.concatenate(
            [np.full(len(r.gt_joints), i, dtype=np.int32) for i, r in enumerate(results)]
        ),
        file_names=np.array([r.name for r in results], dtype=np.str_),
        fps=np.float64(fps),
    )


def format_table(report: dict[str, object]) -> str:
    """Per-file rows and the overall row for the headline metrics."""
    per_file = report["per_file"]
    overall = report["overall"]
    assert isinstance(per_file, dict) and isinstance(overall, dict)
    keys = [k for k in TABLE_KEYS if k in overall]
    width = max([len("overall"), *(len(n) for n in per_file)])
    lines = [" ".join([f"{'file':<{width}}", *(f"{k:>16}" for k in keys)])]
    rows = [*per_file.items(), ("overall", overall)]
    for name, m in rows:
        lines.append(
            " ".join([f"{name:<{width}}", *(f"{m.get(k, float('nan')):>16.3f}" for k in keys)])
        )
    return "\n".join(lines)
