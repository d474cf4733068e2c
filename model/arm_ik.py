"""Hand alignment: bend and swing each arm so its wrist joint lands on its tracker.

The model predicts rotations only and the body hangs from the tracked head, so every error along
the chain head → neck → spine → collar → shoulder → elbow ends up at the wrists, the two joints
whose true positions the trackers give (before this, the shipped models' wrists were ~10 cm off
on validation clips). Per frame and arm, analytic two-bone IK on the published pose:

1. bend the elbow about the arm's plane normal until |wrist − shoulder| is the tracked distance
   (clamped to what the bone lengths can reach);
2. swing the arm about the shoulder by the smallest rotation that points it at the tracker, which
   keeps the elbow's side (the pole) as predicted;
3. the wrist takes the tracker's orientation.

Collars, spine and legs are untouched. Runs on the world-frame pose, for any window model.
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.rotations import axis_angle_to_matrix, normalize, rotation_between
from model.skeleton import PARENTS

# (shoulder, elbow, wrist) joint indices; the shoulder's parent (the collar) stays put.
ARMS = ((16, 18, 20), (17, 19, 21))
# Below this sine of the elbow angle the arm is straight and its bend plane undefined: no bend.
_STRAIGHT = 1e-6
_REACH_MARGIN = 1e-4  # metres kept off full extension, where the bend angle loses precision


def align_arms(
    local: Tensor, global_rot: Tensor, joints: Tensor, wrist_pos: Tensor, wrist_rot: Tensor
) -> tuple[Tensor, Tensor]:
    """Local rotations (n, 22, 3, 3) and joints (n, 22, 3) with the arms aligned.

    local: parent-relative rotations (joint 0 global), global_rot and joints their world-frame FK;
    wrist_pos (n, 2, 3) and wrist_rot (n, 2, 3, 3): the left and right wrist trackers.
    """
    local, glob, joints = local.clone(), global_rot.clone(), joints.clone()
    for k, (s, e, w) in enumerate(ARMS):
        target = wrist_pos[:, k]
        shoulder, elbow, wrist = joints[:, s], joints[:, e], joints[:, w]
        bend = _bend(shoulder, elbow, wrist, target)
        bent_wrist = elbow + (bend @ (wrist - elbow)[..., None])[..., 0]
        swing = rotation_between(bent_wrist - shoulder, target - shoulder)
        glob[:, s] = swing @ glob[:, s]
        glob[:, e] = swing @ bend @ glob[:, e]
        glob[:, w] = wrist_rot[:, k]
        joints[:, e] = shoulder + (swing @ (elbow - shoulder)[..., None])[..., 0]
        joints[:, w] = shoulder + (swing @ (bent_wrist - shoulder)[..., None])[..., 0]
        for j in (s, e, w):
            local[:, j] = glob[:, PARENTS[j]].transpose(-1, -2) @ glob[:, j]
    return local, joints


def _bend(shoulder: Tensor, elbow: Tensor, wrist: Tensor, target: Tensor) -> Tensor:
    """Rotation (n, 3, 3) about the elbow that makes the shoulder–wrist distance the target's."""
    upper, lower = shoulder - elbow, wrist - elbow
    a, b = upper.norm(dim=-1), lower.norm(dim=-1)
    reach = (target - shoulder).norm(dim=-1)
    reach = torch.minimum(
        torch.maximum(reach, (a - b).abs() + _REACH_MARGIN), a + b - _REACH_MARGIN
    )
    cos_now = (upper * lower).sum(-1) / (a * b)
    cos_goal = (a.square() + b.square() - reach.square()) / (2.0 * a * b)
    angle = torch.acos(cos_goal.clamp(-1.0, 1.0)) - torch.acos(cos_now.clamp(-1.0, 1.0))
    normal = torch.linalg.cross(upper, lower, dim=-1)
    straight = normal.norm(dim=-1) < _STRAIGHT * a * b
    # Turning `lower` about upper × lower by +δ opens the elbow angle by δ.
    angle = torch.where(straight, torch.zeros_like(angle), angle)
    return axis_angle_to_matrix(normalize(normal) * angle[..., None])
