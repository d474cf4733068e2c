"""Sampling guidance on the FK joints of x̂₀ (paper §3.4, eqs. 12–16).

Penetration: Σ over knees and ankles of Σ over their k nearest scene points of max(r − ‖j − b‖, 0).
Phase matching: ‖P_upper − P_lower‖ between the PAE phase features of the tracker signal (head,
wrists) and of the same 54-d construction from the generated pelvis and ankles.
Both are differentiable in the motion through `motion_to_joints` (6D → matrices → FK).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from model.rotations import rot6d_to_matrix
from model.signals import tracker_features
from model.skeleton import HEAD, NUM_JOINTS
from model.skeleton_torch import forward_kinematics

CONTACT_JOINTS = (4, 5, 7, 8)  # left/right knee, left/right ankle
LOWER_ANCHORS = (0, 7, 8)  # pelvis, left/right ankle: the lower body's "trackers"
HEAD_POS = slice(12, 15)  # the head's position inside the 54-d signal (tracker 0: 6 + 6, then pos)


def motion_to_joints(motion: Tensor, head_pos: Tensor, offsets: Tensor) -> tuple[Tensor, Tensor]:
    """Global rotations (B, N, 22, 3, 3) and joints (B, N, 22, 3) of motion (B, N, 132).

    Root translation is not predicted: FK at zero translation, then the body is moved so that its
    head joint lands on the tracked head position (B, N, 3), frame by frame.
    """
    local = rot6d_to_matrix(motion.reshape(*motion.shape[:-1], NUM_JOINTS, 6))
    zero = torch.zeros(*motion.shape[:-1], 3, dtype=motion.dtype, device=motion.device)
    g_rot, joints = forward_kinematics(local, zero, offsets)
    root = head_pos - joints[..., HEAD, :]
    return g_rot, joints + root[..., None, :]


def fk_positions(motion: Tensor, offsets: Tensor) -> Tensor:
    """Joint positions at zero head position (geometric losses compare shapes, not placement)."""
    zero = torch.zeros(*motion.shape[:-1], 3, dtype=motion.dtype, device=motion.device)
    return motion_to_joints(motion, zero, offsets)[1]


def penetration_loss(joints: Tensor, scene_points: Tensor, k: int, radius: float) -> Tensor:
    """Eq. 12 for joints (B, N, 22, 3) against scene points (B, P, 3), summed over the batch."""
    j = joints[..., list(CONTACT_JOINTS), :].flatten(1, 2)  # (B, N*4, 3)
    k = min(k, scene_points.shape[1])
    # Which points are the k nearest is piecewise constant in the joints: pick them without
    # autograd (cdist's backward is costly), then differentiate only the k distances per joint.
    with torch.no_grad():
        idx = torch.cdist(j, scene_points).topk(k, dim=-1, largest=False).indices  # (B, M, k)
    rows = torch.arange(j.shape[0], device=j.device)[:, None, None]
    nearest = scene_points[rows, idx]  # (B, M, k, 3)
    dist = (j[:, :, None, :] - nearest).square().sum(-1).clamp_min(1e-12).sqrt()
    return (radius - dist).clamp_min(0.0).sum()


def lower_body_signal(g_rot: Tensor, joints: Tensor, fps: float) -> Tensor:
    """The 54-d tracker construction from the pelvis and ankles: (B, N, 54)."""
    idx = list(LOWER_ANCHORS)
    return tracker_features(g_rot[..., idx, :, :], joints[..., idx, :], fps)


def phase_loss(upper_phase: Tensor, lower_phase: Tensor) -> Tensor:
    """Eq. 13: ‖P_upper − P_lower‖ per window, summed over the batch."""
    return (upper_phase - lower_phase).norm(dim=-1).sum()


def make_guidance(
    *,
    head_pos: Tensor,
    offsets: Tensor,
    scene_points: Tensor | None,
    penetration: tuple[float, int, float] | None,
    phase: tuple[float, Tensor, Callable[[Tensor], Tensor]] | None,
    fps: float,
) -> Callable[[Tensor], Tensor] | None:
    """ℓ_sample(x̂₀) = α ℓ_penetration + β ℓ_phase (eq. 15), or None when both are off.

    penetration: (α, k, r), used only with scene points; phase: (β, P_upper (B, 3h), and the
    function that maps a 54-d signal to phase features: normalisation then the PAE).
    """
    use_pen = penetration is not None and scene_points is not None
    if not use_pen and phase is None:
        return None

    def loss(x0: Tensor) -> Tensor:
        g_rot, joints = motion_to_joints(x0, head_pos, offsets)
        total = x0.new_zeros(())
        if use_pen and penetration is not None and scene_points is not None:
            alpha, k, r = penetration
            total = total + alpha * penetration_loss(joints, scene_points, k, r)
        if phase is not None:
            beta, upper, phase_of = phase
            lower = phase_of(lower_body_signal(g_rot, joints, fps))
            total = total + beta * phase_loss(upper, lower)
        return total

    return loss
