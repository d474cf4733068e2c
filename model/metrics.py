"""Evaluation metrics for full-body motion from sparse trackers, as the field reports them.

Inputs are numpy arrays: local rotations (T, 22, 3, 3) (joint 0 global) and joint positions
(T, 22, 3) in metres, world frame (+Y up); results are plain floats, and every key of
`compute_all` names its unit (`mpjpe_mm`, `jitter_m_s3`, ...).

Rotation error comes in two forms. The headline `mpjre_deg` is the geodesic angle of
R_gt^T R_pred per joint. `mpjre_agrol_deg` is what AGRoL's evaluation code computes: the mean
absolute difference of the axis-angle COMPONENTS (each wrapped into [-π, π]) over all 3 × 22
components — not an angle between rotations, and usually smaller; offered for comparison with
published tables only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from model import rotations_np as rot
from model.skeleton import NUM_JOINTS

SignedDistance = Callable[[np.ndarray], np.ndarray]

HAND_JOINTS = (20, 21)
UPPER_JOINTS = (3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
LOWER_JOINTS = (0, 1, 2, 4, 5, 7, 8, 10, 11)
# Foot skating: (joint, contact height h in metres) — ankles 7, 8 and feet 10, 11.
FOOT_SKATE_JOINTS = ((7, 0.08), (8, 0.08), (10, 0.04), (11, 0.04))
# Knees, ankles and feet: the joints tested for scene penetration.
PENETRATION_JOINTS = (4, 5, 7, 8, 10, 11)
PENETRATION_MARGIN_M = 0.02

_MM = 1000.0


# --- input checks ------------------------------------------------------------------------------


def _check_joints(name: str, joints: np.ndarray, min_frames: int = 1) -> np.ndarray:
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"{name}: expected joints of shape (T, 22, 3), got {joints.shape}")
    if joints.shape[0] < min_frames:
        raise ValueError(f"{name}: needs at least {min_frames} frames, got {joints.shape[0]}")
    if not np.isfinite(joints).all():
        raise ValueError(f"{name}: contains non-finite values")
    return joints


def _check_rotations(name: str, rots: np.ndarray) -> np.ndarray:
    rots = np.asarray(rots, dtype=np.float64)
    if rots.ndim != 4 or rots.shape[1:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"{name}: expected rotations of shape (T, 22, 3, 3), got {rots.shape}")
    if not np.isfinite(rots).all():
        raise ValueError(f"{name}: contains non-finite values")
    return rots


def _pair(
    pred: np.ndarray, gt: np.ndarray, check: Callable[..., np.ndarray], *args: int
) -> tuple[np.ndarray, np.ndarray]:
    p, g = check("pred", pred, *args), check("gt", gt, *args)
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt {g.shape} differ in shape")
    return p, g


# --- rotations ---------------------------------------------------------------------------------


def mpjre_deg(pred_rot: np.ndarray, gt_rot: np.ndarray) -> float:
    """Mean geodesic angle between predicted and true local rotations, degrees."""
    p, g = _pair(pred_rot, gt_rot, _check_rotations)
    return float(np.degrees(rot.geodesic_angle(g, p)).mean())


def mpjre_agrol_deg(pred_rot: np.ndarray, gt_rot: np.ndarray) -> float:
    """AGRoL's MPJRE: mean |axis-angle component difference| (wrapped to ±π), degrees."""
    p, g = _pair(pred_rot, gt_rot, _check_rotations)
    diff = rot.matrix_to_axis_angle(g) - rot.matrix_to_axis_angle(p)
    diff = (diff + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.abs(diff)).mean())


# --- positions ---------------------------------------------------------------------------------


def joint_position_error_mm(
    pred: np.ndarray, gt: np.ndarray, joints: Sequence[int] | None = None
) -> float:
    """Mean Euclidean joint error over frames and the given joints (all 22 by default), mm."""
    p, g = _pair(pred, gt, _check_joints)
    idx = list(range(NUM_JOINTS)) if joints is None else list(joints)
    return float(np.linalg.norm(p[:, idx] - g[:, idx], axis=-1).mean() * _MM)


def mpjpe_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    return joint_position_error_mm(pred, gt)


def mpjve_mm_s(pred: np.ndarray, gt: np.ndarray, fps: float) -> float:
    """Mean per-joint velocity error; velocities are forward differences × fps, mm/s."""
    p, g = _pair(pred, gt, _check_joints, 2)
    dv = np.diff(p, axis=0) - np.diff(g, axis=0)
    return float(np.linalg.norm(dv, axis=-1).mean() * fps * _MM)


def jitter_m_s3(joints: np.ndarray, fps: float) -> float:
    """Mean norm of the third finite difference × fps³ over frames and joints, m/s³.

    Papers (AGRoL, S²Fusion) print this divided by 100 (units of 10² m/s³).
    """
    j = _check_joints("joints", joints, 4)
    return float(np.linalg.norm(np.diff(j, n=3, axis=0), axis=-1).mean() * fps**3)


def foot_skating_mm(joints: np.ndarray, floor_height: float = 0.0) -> float:
    """S²Fusion's foot skating (FS), mm.

    For each of the ankles 7, 8 (h = 0.08 m) and feet 10, 11 (h = 0.04 m) and each step t → t+1
    (t = 0 … T−2): if the joint's height above the floor at frame t, y, is below h, its horizontal
    (x, z) displacement over the step counts with weight 2 − 2^(y/h) (1 at the floor, 0 at h; a
    joint below the floor weighs up to 2); otherwise the step counts 0. FS is the mean over all
    4 × (T−1) (joint, step) pairs, so a clip with no contact has FS 0.
    """
    j = _check_joints("joints", joints, 2)
    terms = []
    for joint, h in FOOT_SKATE_JOINTS:
        y = j[:-1, joint, 1] - floor_height
        step = np.linalg.norm(np.diff(j[:, joint][:, [0, 2]], axis=0), axis=-1)
        weight = np.where(y < h, 2.0 - np.power(2.0, y / h), 0.0)
        terms.append(weight * step)
    return float(np.mean(terms) * _MM)


# --- scene and streaming -----------------------------------------------------------------------


def penetration_rate(
    joints: np.ndarray,
    floor_height: float = 0.0,
    signed_distance: SignedDistance | None = None,
    margin: float = PENETRATION_MARGIN_M,
) -> float:
    """Share of frames (0–1) with a knee, ankle or foot more than `margin` inside the scene.

    Inside means below the floor by > margin, or — when `signed_distance` is given (points
    (M, 3) → (M,), positive inside a closed mesh, like `trimesh.proximity.signed_distance`) —
    deeper than margin inside the mesh. Bare point clouds have no inside: pass no function.
    """
    j = _check_joints("joints", joints)
    pts = j[:, list(PENETRATION_JOINTS)]  # (T, 6, 3)
    inside = pts[..., 1] - floor_height < -margin
    if signed_distance is not None:
        sd = np.asarray(signed_distance(pts.reshape(-1, 3)), dtype=np.float64)
        if sd.shape != (pts.shape[0] * pts.shape[1],):
            raise ValueError(f"signed_distance returned shape {sd.shape}, expected ({sd.size},)")
        inside |= sd.reshape(pts.shape[:2]) > margin
    return float(inside.any(axis=1).mean())


def seam_jump_mm(joints: np.ndarray, seams: Sequence[int]) -> float:
    """Mean joint displacement across window seams minus the mean displacement within windows.

    A seam s is the first frame of a newly published chunk; its step is s−1 → s. Every other
    step t−1 → t (1 ≤ t < T) is within a window. Displacements are averaged over the 22 joints.
    """
    j = _check_joints("joints", joints, 2)
    seam_idx = sorted(set(int(s) for s in seams))
    if not seam_idx or seam_idx[0] < 1 or seam_idx[-1] >= len(j):
        raise ValueError(f"seams must be non-empty frame indices in [1, {len(j) - 1}]: {seams}")
    step = np.linalg.norm(np.diff(j, axis=0), axis=-1).mean(axis=1)  # step[t-1] is t-1 → t
    at_seam = np.zeros(len(step), dtype=bool)
    at_seam[np.array(seam_idx) - 1] = True
    if at_seam.all():
        raise ValueError("every step is a seam: no within-window steps to compare against")
    return float((step[at_seam].mean() - step[~at_seam].mean()) * _MM)


# --- everything --------------------------------------------------------------------------------


def compute_all(
    *,
    pred_joints: np.ndarray | None = None,
    gt_joints: np.ndarray | None = None,
    pred_rot: np.ndarray | None = None,
    gt_rot: np.ndarray | None = None,
    fps: float = 30.0,
    floor_height: float = 0.0,
    signed_distance: SignedDistance | None = None,
    seams: Sequence[int] | None = None,
) -> dict[str, float]:
    """Every metric the inputs allow, keyed with units.

    Rotations (pred and gt) give `mpjre_deg`, `mpjre_agrol_deg`. Joints (pred and gt, ≥ 4 frames)
    give `mpjpe_mm`, `mpjve_mm_s`, `hand_pe_mm`, `upper_pe_mm`, `lower_pe_mm`, `root_pe_mm`,
    `jitter_m_s3`, `jitter_1e2_m_s3` (the papers' /100 form), `gt_jitter_m_s3`, `fs_mm`,
    `gt_fs_mm`, `penetration_pct`, `gt_penetration_pct`; with `seams`, `seam_jump_mm` and
    `gt_seam_jump_mm` (the same measure on the ground truth, its noise floor).
    """
    out: dict[str, float] = {}
    if (pred_rot is None) != (gt_rot is None) or (pred_joints is None) != (gt_joints is None):
        raise ValueError("give predictions and ground truth together (rotations and/or joints)")
    if pred_rot is not None and gt_rot is not None:
        out["mpjre_deg"] = mpjre_deg(pred_rot, gt_rot)
        out["mpjre_agrol_deg"] = mpjre_agrol_deg(pred_rot, gt_rot)
    if pred_joints is not None and gt_joints is not None:
        p, g = _pair(pred_joints, gt_joints, _check_joints, 4)
        out["mpjpe_mm"] = mpjpe_mm(p, g)
        out["mpjve_mm_s"] = mpjve_mm_s(p, g, fps)
        out["hand_pe_mm"] = joint_position_error_mm(p, g, HAND_JOINTS)
        out["upper_pe_mm"] = joint_position_error_mm(p, g, UPPER_JOINTS)
        out["lower_pe_mm"] = joint_position_error_mm(p, g, LOWER_JOINTS)
        out["root_pe_mm"] = joint_position_error_mm(p, g, (0,))
        out["jitter_m_s3"] = jitter_m_s3(p, fps)
        out["jitter_1e2_m_s3"] = out["jitter_m_s3"] / 100.0
        out["gt_jitter_m_s3"] = jitter_m_s3(g, fps)
        out["fs_mm"] = foot_skating_mm(p, floor_height)
        out["gt_fs_mm"] = foot_skating_mm(g, floor_height)
        out["penetration_pct"] = 100.0 * penetration_rate(p, floor_height, signed_distance)
        out["gt_penetration_pct"] = 100.0 * penetration_rate(g, floor_height, signed_distance)
        if seams is not None:
            out["seam_jump_mm"] = seam_jump_mm(p, seams)
            # The truth at the same seams: the jump a seamless prediction would still show, since
            # the motion's own speed differs between seam and non-seam steps.
            out["gt_seam_jump_mm"] = seam_jump_mm(g, seams)
    elif seams is not None:
        raise ValueError("seam_jump_mm needs pred_joints")
    if not out:
        raise ValueError("nothing to evaluate: pass rotations and/or joints")
    return out


def compute_per_file(
    file_id: np.ndarray,
    *,
    pred_joints: np.ndarray | None = None,
    gt_joints: np.ndarray | None = None,
    pred_rot: np.ndarray | None = None,
    gt_rot: np.ndarray | None = None,
    fps: float = 30.0,
    floor_height: float = 0.0,
    seams: Sequence[int] | None = None,
) -> dict[str, float]:
    """`compute_all` over several files concatenated along time (as `evaluate` saves them).

    `file_id` (T,) labels each frame; each file's frames must be contiguous. Metrics are computed
    per file — so no velocity or jitter spans two files — and averaged weighted by frame count.
    Global `seams` are mapped into each file; a seam on a file's first frame is dropped.
    """
    ids = np.asarray(file_id)
    if ids.ndim != 1:
        raise ValueError(f"file_id: expected shape (T,), got {ids.shape}")
    bounds = np.flatnonzero(np.diff(ids) != 0) + 1
    starts, ends = np.r_[0, bounds], np.r_[bounds, len(ids)]
    if len(set(ids[starts].tolist())) != len(starts):
        raise ValueError("file_id: each file's frames must be contiguous")
    totals: dict[str, float] = {}
    weights: dict[str, float] = {}
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        local = None if seams is None else [s - a for s in seams if a < s < b]
        part = compute_all(
            pred_joints=None if pred_joints is None else pred_joints[a:b],
            gt_joints=None if gt_joints is None else gt_joints[a:b],
            pred_rot=None if pred_rot is None else pred_rot[a:b],
            gt_rot=None if gt_rot is None else gt_rot[a:b],
            fps=fps,
            floor_height=floor_height,
            seams=local or None,
        )
        for key, value in part.items():
            totals[key] = totals.get(key, 0.0) + value * (b - a)
            weights[key] = weights.get(key, 0.0) + (b - a)
    return {key: totals[key] / weights[key] for key in totals}
