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

Body size: `body_scale` S builds the ground truth on the ×S skeleton (bones and root translation
scaled about the floor, so the feet stay on it; rotations unchanged), and `assume_scale` chooses
what the model is told (`model.body_scale`): the true S, S from a calibration capture, the online
estimate, or nothing (S = 1).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from drivers.base import Role, TrackerSample
from drivers.calibration import EYE_HEIGHT_RATIO, calibrate, calibration_pose, rest_stature
from model.baseline import Baseline
from model.body_scale import BodyScale, StatureEstimator
from model.data.readers import find_mocap_files, read_mocap
from model.data.retarget import retarget
from model.eval_batch import DEFAULT_SETTINGS, ClipJob, InferenceSettings, resolved, run_batched
from model.metrics import compute_all
from model.rotations import matrix_to_rot6d
from model.s2fusion import S2Fusion
from model.sampler import OfflineResult
from model.scene import Scene
from model.scene_synthesis import EVAL_SYNTHESIS, contact_height, synthesize_scene, with_offset
from model.skeleton import HEAD, LEFT_WRIST, NUM_JOINTS, RIGHT_WRIST

Mode = Literal["streaming", "offline"]
AssumeScale = Literal["true", "calibrated", "estimated", "none"]
ASSUME_SCALES: tuple[AssumeScale, ...] = ("true", "calibrated", "estimated", "none")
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
    per_joint_mpjpe_mm: np.ndarray  # (22,) mean over the clip's frames


@dataclass
class GroundTruth:
    """A retargeted clip: joints (T, 22, 3) world, local rotations (T, 22, 3, 3) (joint 0
    global), and its head/wrist poses as the tracker signal (T, 3, 3) / (T, 3, 4)."""

    name: str
    joints: np.ndarray
    local_rot: np.ndarray
    tracker_pos: np.ndarray
    tracker_quat: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.joints)


def load_ground_truth(
    path: str | Path, fps: float = 30.0, asf: str | Path | None = None
) -> GroundTruth:
    """Read → retarget (SMPL-22 at `fps`) → ground truth, once per clip for any number of runs."""
    path = Path(path)
    is_amc = path.name.lower().endswith((".amc", ".amc.gz"))
    clip = retarget(read_mocap(path, asf=asf if is_amc else None), target_fps=fps)
    _, joints = clip.fk()
    tpos, tquat = clip.tracker_poses()
    return GroundTruth(path.name, joints, clip.local_matrix, tpos, tquat)


def clip_scene(
    gt: GroundTruth, scene: Scene | None = None, world_offset: float = 0.0, seed: int = 0
) -> Scene:
    """The evaluation scene of a clip (a given one, or synthesized from its motion and seed),
    lifted by `world_offset` together with the motion (`lifted`)."""
    if scene is None:
        synth = synthesize_scene(gt.joints, np.random.default_rng(seed), EVAL_SYNTHESIS)
        return with_offset(synth, world_offset).scene
    return _moved(scene, world_offset)


def lifted(gt: GroundTruth, world_offset: float) -> GroundTruth:
    if world_offset == 0.0:
        return gt
    lift = np.array([0.0, world_offset, 0.0])
    return dataclasses.replace(
        gt, joints=gt.joints + lift, tracker_pos=gt.tracker_pos + lift.astype(gt.tracker_pos.dtype)
    )


def scaled(gt: GroundTruth, s: float, floor: float) -> GroundTruth:
    """The clip on the ×S skeleton: every position scaled by S about the floor point below the
    world origin (bones, root and trackers; feet stay on the floor), rotations unchanged."""
    if s == 1.0:
        return gt
    f = np.array([0.0, floor, 0.0])
    return dataclasses.replace(
        gt,
        joints=f + s * (gt.joints - f),
        tracker_pos=(f + s * (gt.tracker_pos - f)).astype(gt.tracker_pos.dtype),
    )


def ground_floor(gt: GroundTruth, scene: Scene | None) -> float:
    """The floor a clip's body stands on: the given scene's, else the contact height the
    synthesized evaluation scene puts its floor at."""
    if scene is not None:
        return float(scene.floor_height)
    return float(contact_height(gt.joints, EVAL_SYNTHESIS.contact_percentile))


def calibrated_scale(s: float, seed: int = 0, noise_m: float = 0.005) -> float:
    """S as `drivers.calibration.calibrate` measures it from a 1 s T-pose capture of the ×S
    body: the headset at eye level (`EYE_HEIGHT_RATIO` of the stature) 10 cm in front of the
    head joint, the grips on the wrists, each sample with `noise_m` of Gaussian position noise,
    the floor at y = 0 (stage space) given."""
    rng = np.random.default_rng(seed)
    stature = s * rest_stature()
    _, rest = calibration_pose("tpose")
    foot = min(rest[10, 1], rest[11, 1]) - 0.055
    joints = (rest - np.array([0.0, foot, 0.0])) * s
    eye = joints[HEAD] + np.array([0.0, EYE_HEIGHT_RATIO * stature - joints[HEAD, 1], 0.10])
    where = {
        Role.HEAD: eye,
        Role.LEFT_HAND: joints[LEFT_WRIST],
        Role.RIGHT_HAND: joints[RIGHT_WRIST],
    }
    capture = [
        TrackerSample(
            role=role,
            t_host_ns=i * 11_111_111,
            position=p + rng.normal(scale=noise_m, size=3),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
        )
        for i in range(90)
        for role, p in where.items()
    ]
    return calibrate(capture, pose="tpose", floor_y=0.0).user_height_m / rest_stature()


def told_body(assume: AssumeScale, s: float, seed: int = 0) -> BodyScale | StatureEstimator:
    """What the sampler is told of the user's size under `assume`."""
    if assume == "true":
        return BodyScale(s, "create")
    if assume == "calibrated":
        return BodyScale(calibrated_scale(s, seed), "calibration")
    if assume == "estimated":
        return StatureEstimator()
    if assume == "none":
        return BodyScale()
    raise ValueError(f"unknown assume_scale {assume!r}; expected one of {ASSUME_SCALES}")


def score(gt: GroundTruth, out: OfflineResult, scene: Scene, fps: float) -> FileResult:
    """Metrics of one clip's sampler output against its (lifted) ground truth."""
    if len(out.joints) != gt.num_frames:
        raise ValueError(
            f"{gt.name}: sampler returned {len(out.joints)} frames for {gt.num_frames}"
        )
    metrics = compute_all(
        pred_joints=out.joints,
        gt_joints=gt.joints,
        pred_rot=out.local_rot,
        gt_rot=gt.local_rot,
        fps=fps,
        floor_height=scene.floor_height,
        signed_distance=_sdf(scene),
        # No seam (one window) or every step a seam (stride 1): the seam jump is undefined.
        seams=out.seams if 0 < len(out.seams) < gt.num_frames - 1 else None,
    )
    per_joint = np.linalg.norm(out.joints - gt.joints, axis=-1).mean(axis=0) * 1000.0
    return FileResult(
        name=gt.name,
        metrics=metrics,
        pred_joints=out.joints.astype(np.float32),
        gt_joints=gt.joints.astype(np.float32),
        pred_rot6d=_rot6d(out.local_rot),
        gt_rot6d=_rot6d(gt.local_rot),
        per_joint_mpjpe_mm=per_joint,
    )


def evaluate_clips(
    model: S2Fusion | Baseline,
    clips: Sequence[GroundTruth],
    *,
    mode: Mode = "streaming",
    settings: InferenceSettings = DEFAULT_SETTINGS,
    scene: Scene | None = None,
    world_offset: float = 0.0,
    seed: int = 0,
    batch: int = 32,
    on_done: Callable[[int, FileResult], None] | None = None,
    clip_scenes: Sequence[Scene] | None = None,
    body_scale: float = 1.0,
    assume_scale: AssumeScale = "none",
) -> list[FileResult]:
    """Every clip through the batched streaming sampler (`model.eval_batch`); offline mode sets
    stride = window. The model's config should already carry `settings` (`eval_batch.apply`).

    clip_scenes: each clip's scene at offset 0 (`clip_scene(gt, scene, 0.0, seed)`), when the
    caller keeps them for several runs; they are then moved by `world_offset` like the motion.
    body_scale, assume_scale: the ground truth on the ×S skeleton, and what the model is told
    (module docstring); clip_scenes must then be the scaled clips' scenes.
    """
    if mode not in ("streaming", "offline"):
        raise ValueError(f"unknown mode {mode!r}; expected 'streaming' or 'offline'")
    if assume_scale not in ASSUME_SCALES:
        raise ValueError(f"unknown assume_scale {assume_scale!r}; expected one of {ASSUME_SCALES}")
    if body_scale != 1.0:
        clips = [scaled(gt, body_scale, ground_floor(gt, scene)) for gt in clips]
    if mode == "offline":
        settings = dataclasses.replace(settings, stride=model.cfg.window)
    if clip_scenes is None:
        scenes = [clip_scene(gt, scene, world_offset, seed) for gt in clips]
    elif len(clip_scenes) != len(clips):
        raise ValueError(f"{len(clip_scenes)} clip scenes for {len(clips)} clips")
    else:
        scenes = [_moved(sc, world_offset) for sc in clip_scenes]
    moved = [lifted(gt, world_offset) for gt in clips]
    # Every model's feet stand on the clip's scene (a model that does not read it gets no crops).
    jobs = [
        ClipJob(
            gt.tracker_pos,
            gt.tracker_quat,
            sc,
            told_body(assume_scale, body_scale, seed + i),
        )
        for i, (gt, sc) in enumerate(zip(moved, scenes, strict=True))
    ]
    results: list[FileResult | None] = [None] * len(clips)

    def done(i: int, out: OfflineResult) -> None:
        results[i] = score(moved[i], out, scenes[i], model.cfg.fps)
        if on_done is not None:
            on_done(i, results[i])  # type: ignore[arg-type]

    run_batched(model, jobs, settings, seed=seed, batch=batch, on_done=done)
    return [r for r in results if r is not None]


def summarize(results: Sequence[FileResult]) -> dict[str, object]:
    """Frame-weighted overall metrics, per-joint MPJPE and per-file metrics."""
    frames = np.array([len(r.gt_joints) for r in results], dtype=np.float64)
    overall = {}
    for k in sorted(set.union(*(set(r.metrics) for r in results))):
        # seam_jump_mm: over the clips that have seams (a one-window clip has none)
        have = [(r.metrics[k], len(r.gt_joints)) for r in results if k in r.metrics]
        overall[k] = float(np.average([v for v, _ in have], weights=[n for _, n in have]))
    per_joint = np.average([r.per_joint_mpjpe_mm for r in results], axis=0, weights=frames)
    return {
        "overall": overall,
        "per_joint_mpjpe_mm": [float(v) for v in per_joint],
        "per_file": {r.name: r.metrics for r in results},
        "frames": int(frames.sum()),
        "files": len(results),
    }


def evaluate(
    model: S2Fusion | Baseline,
    paths: Sequence[str | Path],
    *,
    mode: Mode = "streaming",
    settings: InferenceSettings = DEFAULT_SETTINGS,
    scene: Scene | None = None,
    world_offset: float = 0.0,
    seed: int = 0,
    asf: str | Path | None = None,
    batch: int = 32,
    log: Log = _stderr,
    body_scale: float = 1.0,
    assume_scale: AssumeScale = "none",
) -> tuple[dict[str, object], list[FileResult]]:
    """Metrics `{"overall": {...}, "per_file": {name: {...}}, ...}` and per-file arrays."""
    if mode not in ("streaming", "offline"):
        raise ValueError(f"unknown mode {mode!r}; expected 'streaming' or 'offline'")
    files = find_mocap_files(paths)
    if not files:
        raise ValueError(f"no mocap files under {[str(p) for p in paths]}")
    clips = [load_ground_truth(f, model.cfg.fps, asf) for f in files]
    used = resolved(model, settings)
    if mode == "offline":
        used["stride"] = model.cfg.window

    def done(i: int, res: FileResult) -> None:
        log(f"[evaluate] {res.name}: MPJPE {res.metrics['mpjpe_mm']:.1f} mm")

    results = evaluate_clips(
        model, clips, mode=mode, settings=settings, scene=scene, world_offset=world_offset,
        seed=seed, batch=batch, on_done=done, body_scale=body_scale, assume_scale=assume_scale,
    )  # fmt: skip
    summary = summarize(results)
    report: dict[str, object] = {
        "overall": summary["overall"],
        "per_joint_mpjpe_mm": summary["per_joint_mpjpe_mm"],
        "per_file": summary["per_file"],
        "settings": {
            "mode": mode,
            **used,
            "world_offset_m": world_offset,
            "body_scale": body_scale,
            "assume_scale": assume_scale,
            "seed": seed,
            "scene": scene.name if scene is not None else "synthetic (ground plane + furniture)",
            "frames": summary["frames"],
            "files": summary["files"],
            "overall_weighting": "per-file metrics averaged weighted by frame count (seam jump: "
            "over the files that have seams)",
            "mpjre_deg": "geodesic angle; mpjre_agrol_deg is AGRoL's axis-angle variant",
        },
    }
    return report, results


def val_files(data: Sequence[str | Path], val_clips: Sequence[str]) -> list[Path]:
    """The files under `data` of a checkpoint's `data.val_clips`, in that order. Clip names are
    `model.dataset`'s: the file name up to its first dot (`dataset-1_bow_active_001.bvh.gz` →
    `dataset-1_bow_active_001`); each clip must be found exactly once."""
    by_name: dict[str, list[Path]] = {}
    for f in find_mocap_files(data):
        by_name.setdefault(f.name.split(".")[0], []).append(f)
    missing = [c for c in val_clips if c not in by_name]
    if missing:
        raise ValueError(
            f"{len(missing)} of the {len(val_clips)} validation clips are not under "
            f"{[str(d) for d in data]}: {missing[:5]}"
        )
    twice = [c for c in val_clips if len(by_name[c]) > 1]
    if twice:
        raise ValueError(f"validation clips found more than once under {list(data)}: {twice[:5]}")
    return [by_name[c][0] for c in val_clips]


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
    gt = load_ground_truth(path, model.cfg.fps, asf)
    res = evaluate_clips(
        model, [gt], mode=mode, scene=scene, world_offset=world_offset, seed=seed, batch=1
    )
    return res[0]


def _sdf(scene: Scene) -> Callable[[np.ndarray], np.ndarray] | None:
    """The scene's signed distance for the penetration metric (None: floor test only).

    Exact signed distance costs O(points x faces) and dominated evaluation time, so when the mesh
    is made of closed parts (the synthesized floor slab and boxes) it is computed only for points
    inside some part's bounding box; every other point is outside the mesh (distance <= 0) and
    gets 0, which is all the metric asks (depth > margin). Open meshes: exact everywhere.
    """
    if scene.mesh is None:
        return None
    parts = scene.mesh.split(only_watertight=False)
    closed = len(parts) > 0 and all(p.is_watertight for p in parts)
    bounds = np.stack([p.bounds for p in parts]) if closed else None  # (P, 2, 3)

    def sdf(q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
        if bounds is None:
            out = scene.signed_distance(q)
            assert out is not None
            return out
        inside = (q[:, None] >= bounds[None, :, 0]) & (q[:, None] <= bounds[None, :, 1])
        cand = np.all(inside, axis=-1).any(axis=1)
        out = np.zeros(len(q))
        if cand.any():
            exact = scene.signed_distance(q[cand])
            assert exact is not None
            out[cand] = exact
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
