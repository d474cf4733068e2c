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

import numpy as np

from model import rotations_np as rnp
from model.skeleton import PARENTS

# (shoulder, elbow, wrist) joint indices; the shoulder's parent (the collar) stays put.
ARMS = ((16, 18, 20), (17, 19, 21))
# Below this sine of the elbow angle the arm is straight and its bend plane undefined: no bend.
_STRAIGHT = 1e-6
_REACH_MARGIN = 1e-4  # metres kept off full extension, where the bend angle loses precision
_EPS = 1e-12


def align_arms(
    local: np.ndarray,
    global_rot: np.ndarray,
    joints: np.ndarray,
    wrist_pos: np.ndarray,
    wrist_rot: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (n, 22, 3, 3) and joints (n, 22, 3) with the arms aligned.

    local: parent-relative rotations (joint 0 global), global_rot and joints their world-frame FK;
    wrist_pos (n, 2, 3) and wrist_rot (n, 2, 3, 3): the left and right wrist trackers. Numpy,
    because it runs on every published frame: on a frame's few 3-vectors torch's per-op overhead
    came to 2.4 ms, numpy takes 0.9 ms.
    """
    local, glob, joints = local.copy(), global_rot.copy(), joints.copy()
    for k, (s, e, w) in enumerate(ARMS):
        target = wrist_pos[:, k]
        shoulder, elbow, wrist = joints[:, s], joints[:, e], joints[:, w]
        bend = _bend(shoulder, elbow, wrist, target)
        bent_wrist = elbow + _apply(bend, wrist - elbow)
        swing = rnp.swing(bent_wrist - shoulder, target - shoulder)
        glob[:, s] = swing @ glob[:, s]
        glob[:, e] = swing @ bend @ glob[:, e]
        glob[:, w] = wrist_rot[:, k]
        joints[:, e] = shoulder + _apply(swing, elbow - shoulder)
        joints[:, w] = shoulder + _apply(swing, bent_wrist - shoulder)
        for j in (s, e, w):
            local[:, j] = np.swapaxes(glob[:, PARENTS[j]], -1, -2) @ glob[:, j]
    return local, joints


def _apply(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (rot @ v[..., None])[..., 0]


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v * v).sum(-1))


def _bend(
    shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """Rotation (n, 3, 3) about the elbow that makes the shoulder–wrist distance the target's."""
    upper, lower = shoulder - elbow, wrist - elbow
    a, b = _norm(upper), _norm(lower)
    reach = np.clip(_norm(target - shoulder), np.abs(a - b) + _REACH_MARGIN, a + b - _REACH_MARGIN)
    cos_now = (upper * lower).sum(-1) / (a * b)
    cos_goal = (a * a + b * b - reach * reach) / (2.0 * a * b)
    angle = np.arccos(np.clip(cos_goal, -1.0, 1.0)) - np.arccos(np.clip(cos_now, -1.0, 1.0))
    normal = np.cross(upper, lower)
    # Turning `lower` about upper × lower by +δ opens the elbow angle by δ; a straight arm: none.
    angle = np.where(_norm(normal) < _STRAIGHT * a * b, 0.0, angle)
    return rnp.rodrigues(normal / np.maximum(_norm(normal), _EPS)[..., None], angle)
