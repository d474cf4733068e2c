"""BVH writer for SMPL-22 motion (the reader is `model.data.bvh`).

The file is standard BVH as Blender, MotionBuilder and the project's reader open it: the pelvis is
the ROOT with `Xposition Yposition Zposition Zrotation Xrotation Yrotation`, every other joint has
the three rotation channels, and the chain ends (head, wrists, feet) carry an End Site. Rotation
channels are intrinsic in the listed order, R = Rz · Rx · Ry (degrees), so a joint's matrix is
its local (parent-relative) rotation; the world is +Y up, right-handed, as in the project.
OFFSETs are the body's rest offsets, so the rest pose is SMPL's T-pose facing +Z.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model import rotations_np as rot
from model.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

# File units per metre for the accepted `units=` values.
UNITS_PER_METRE: dict[str, float] = {"m": 1.0, "cm": 100.0}
ROTATION_ORDER = "ZXY"
_ROTATION_CHANNELS = " ".join(f"{axis}rotation" for axis in ROTATION_ORDER)
# End Sites continue the last bone of each chain end (SMPL has no joint beyond them).
_END_SITE_FROM_BONE = 0.5


def _children(j: int) -> list[int]:
    return [c for c in range(NUM_JOINTS) if PARENTS[c] == j]


def _vec(v: np.ndarray, scale: float) -> str:
    return " ".join(f"{x * scale:.6f}" for x in v)


def _joint_lines(j: int, depth: int, offsets: np.ndarray, scale: float) -> list[str]:
    """One joint's block, its children's blocks inside it (tab-indented)."""
    pad = "\t" * depth
    if j == 0:
        head = f"ROOT {JOINT_NAMES[0]}"
        channels = f"6 Xposition Yposition Zposition {_ROTATION_CHANNELS}"
        offset = np.zeros(3)  # the root's position comes from its channels every frame
    else:
        head = f"{pad}JOINT {JOINT_NAMES[j]}"
        channels = f"3 {_ROTATION_CHANNELS}"
        offset = offsets[j]
    lines = [
        head,
        f"{pad}{{",
        f"{pad}\tOFFSET {_vec(offset, scale)}",
        f"{pad}\tCHANNELS {channels}",
    ]
    kids = _children(j)
    for c in kids:
        lines += _joint_lines(c, depth + 1, offsets, scale)
    if not kids:
        inner = pad + "\t"
        end = _vec(offsets[j] * _END_SITE_FROM_BONE, scale)
        lines += [f"{inner}End Site", f"{inner}{{", f"{inner}\tOFFSET {end}", f"{inner}}}"]
    return [*lines, f"{pad}}}"]


def _depth_first() -> list[int]:
    """Joint indices in the order their channels appear (the hierarchy's depth-first order)."""
    order: list[int] = []
    stack = [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(_children(j)))
    return order


def smpl_bvh_text(
    local_quat: np.ndarray,
    root_translation: np.ndarray,
    offsets: np.ndarray,
    *,
    frame_time: float,
    units: str = "m",
) -> str:
    """BVH text for T frames of SMPL-22 motion.

    local_quat: (T, 22, 4) parent-relative rotations (x, y, z, w), joint 0 global.
    root_translation: (T, 3) pelvis position in world, metres. offsets: (22, 3) `Body.offsets`.
    """
    if units not in UNITS_PER_METRE:
        raise ValueError(f"unknown units {units!r}; expected one of {sorted(UNITS_PER_METRE)}")
    quat = np.asarray(local_quat, dtype=np.float64)
    root = np.asarray(root_translation, dtype=np.float64)
    frames = quat.shape[0]
    if frames < 1 or quat.shape[1:] != (NUM_JOINTS, 4) or root.shape != (frames, 3):
        raise ValueError(
            f"expected (T>=1, {NUM_JOINTS}, 4) rotations and (T, 3) root translations, "
            f"got {quat.shape} and {root.shape}"
        )
    if not frame_time > 0:
        raise ValueError(f"frame time must be positive, got {frame_time}")
    scale = UNITS_PER_METRE[units]
    euler = rot.matrix_to_euler_zxy(rot.quat_to_matrix(quat))  # (T, 22, 3), normalises the quats
    motion = np.concatenate([root * scale, euler[:, _depth_first()].reshape(frames, -1)], axis=1)
    lines = ["HIERARCHY", *_joint_lines(0, 0, np.asarray(offsets, dtype=np.float64), scale)]
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {frame_time:.8f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in motion]
    return "\n".join(lines) + "\n"


def write_smpl_bvh(
    path: str | Path,
    local_quat: np.ndarray,
    root_translation: np.ndarray,
    offsets: np.ndarray,
    *,
    frame_time: float,
    units: str = "m",
) -> None:
    text = smpl_bvh_text(local_quat, root_translation, offsets, frame_time=frame_time, units=units)
    Path(path).write_text(text, encoding="utf-8")
