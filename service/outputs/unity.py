"""Our world frame → Unity's, for the OSC outputs (VMC, VRChat trackers).

Ours: right-handed, +Y up, metres; the SMPL rest pose faces +Z and +X is the subject's LEFT.
Unity: left-handed, +Y up, metres; a humanoid avatar's rest pose faces +Z and +X is the
character's RIGHT (VRM avatars, which VMC drives, are normalised to that T-pose).

Keeping up and forward and flipping left/right matches both rests, so the map is the mirror of X,
S = diag(−1, 1, 1):

    position (x, y, z)       → (−x, y, z)
    rotation R               → S·R·S
    quaternion (x, y, z, w)  → (x, −y, −z, w)

A reflection sends a rotation by θ about axis a to a rotation by θ about det(S)·S·a = (aₓ, −a_y,
−a_z), hence the quaternion signs. Unity builds its matrices from a quaternion with the same
formula as we do (its left-handedness lies in the axes, not the algebra), so the mirrored
quaternion is what Unity's `Quaternion` holds. Check: our +90° about +Y turns the face from +Z
towards +X (the subject's left); it becomes (0, −0.707, 0, 0.707), Unity's `Euler(0, −90, 0)`,
a turn towards −X, which is the character's left.

This mirror is not `docs/protocol.md` §6's Unity conversion (mirror Z): that one keeps our world
axes and leaves the body facing −Z; this one turns the result 180° about Y so that a rest pose
is a Unity avatar's rest pose. Being a fixed basis change, it applies alike to local and global
rotations.
"""

from __future__ import annotations

import numpy as np

from model.rotations_np import matrix_to_euler_yxz

_POSITION_SIGNS = np.array([-1.0, 1.0, 1.0])
_QUAT_SIGNS = np.array([1.0, -1.0, -1.0, 1.0])
_MIRROR = np.diag(_POSITION_SIGNS)


def position(p: np.ndarray) -> np.ndarray:
    """Positions (..., 3) in Unity's frame."""
    return np.asarray(p, dtype=np.float64) * _POSITION_SIGNS


def quaternion(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) (x, y, z, w) in Unity's frame."""
    return np.asarray(q, dtype=np.float64) * _QUAT_SIGNS


def matrix(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) in Unity's frame."""
    return _MIRROR @ np.asarray(m, dtype=np.float64) @ _MIRROR


def euler_degrees(m_unity: np.ndarray) -> np.ndarray:
    """Unity Euler angles (..., 3) in degrees, in (−180, 180], of rotation matrices already in
    Unity's frame (`matrix`).

    Unity's convention (`Transform.eulerAngles`, `Quaternion.Euler`): rotate about Z, then X,
    then Y, each about the fixed axes, so R = Ry(y)·Rx(x)·Rz(z). Multiplying out gives
    R[1,2] = −sin x, R[0,2] / R[2,2] = tan y, R[1,0] / R[1,1] = tan z. At x = ±90° (gimbal
    lock) only y ± z is defined; z is then 0 and y comes from R[0,0] and R[2,0].
    """
    out = matrix_to_euler_yxz(m_unity)[..., [1, 0, 2]]
    return np.where(out <= -180.0, out + 360.0, out)
