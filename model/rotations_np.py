"""Rotation conversions in numpy: the float64 twin of `model.rotations` (same names, same maths).

Drivers, data tools, metrics and the client stay in numpy without importing torch. Every function
takes array-likes with any leading batch shape and returns float64 arrays; conventions and edge
handling are those of `model.rotations` (quaternions (x, y, z, w), 6D = first two columns, matrices
act on column vectors), and tests/model/test_rotations.py holds both to the same checks. Also the
numpy-only helpers with no torch caller: Euler angles for the mocap readers and writers and
Unity, Rodrigues' formula for the IK passes, and a plain-float product for per-sample paths.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

_EPS = 1e-12
_EYE = np.eye(3)
# axis @ _SKEW is the cross-product matrix [a]x, flattened row-major.
_SKEW = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    ]
)

Quat = tuple[float, float, float, float]


def _f64(a: ArrayLike) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=-1, keepdims=True)


def normalize(v: ArrayLike) -> np.ndarray:
    v = _f64(v)
    return v / np.maximum(_norm(v), _EPS)


# --- quaternions -----------------------------------------------------------------------------


def quat_normalize(q: ArrayLike) -> np.ndarray:
    """Unit quaternion with w >= 0 (one representative of q and -q)."""
    q = normalize(q)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_conj(q: ArrayLike) -> np.ndarray:
    q = _f64(q)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_mul(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    a, b = _f64(a), _f64(b)
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - (av * bv).sum(-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def quat_rotate(q: ArrayLike, v: ArrayLike) -> np.ndarray:
    """Rotate vectors v (..., 3) by quaternions q (..., 4)."""
    q, v = normalize(q), _f64(v)
    qv, qw = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(qv, v)
    return v + qw * t + np.cross(qv, t)


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    q = normalize(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz),
        2 * (xy - wz),
        2 * (xz + wy),
        2 * (xy + wz),
        1 - 2 * (xx + zz),
        2 * (yz - wx),
        2 * (xz - wy),
        2 * (yz + wx),
        1 - 2 * (xx + yy),
    ]
    return np.stack(rows, axis=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: ArrayLike) -> np.ndarray:
    """Shepperd's method: pick the largest of 4 candidate pivots, so it is exact near 180°."""
    m = _f64(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # Candidate i is built from 4*q_i^2 = pivot_i; rows are (x, y, z, w) * 4 * q_i.
    cands = np.stack(
        [
            np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], -1),
            np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], -1),
            np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], -1),
            np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + tr], -1),
        ],
        axis=-2,
    )
    pivots = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + tr], -1)
    best = pivots.argmax(axis=-1)[..., None, None]
    q = np.take_along_axis(cands, best, axis=-2)[..., 0, :]
    return quat_normalize(q)


def quat_to_axis_angle(q: ArrayLike) -> np.ndarray:
    q = quat_normalize(q)
    v, w = q[..., :3], q[..., 3:]
    s = _norm(v)
    angle = 2.0 * np.arctan2(s, w)
    # angle / s -> 2 / w as s -> 0 (the torch twin needs the series for finite gradients).
    factor = np.where(s < 1e-6, 2.0 / np.maximum(w, _EPS), angle / np.maximum(s, _EPS))
    return v * factor


def axis_angle_to_quat(aa: ArrayLike) -> np.ndarray:
    aa = _f64(aa)
    angle = _norm(aa)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 - angle^2/48 near zero.
    k = np.where(angle < 1e-6, 0.5 - angle * angle / 48.0, np.sin(half) / np.maximum(angle, _EPS))
    return np.concatenate([aa * k, np.cos(half)], axis=-1)


def quat_slerp(a: ArrayLike, b: ArrayLike, t: ArrayLike, nlerp_above: float = 1.0) -> np.ndarray:
    """Shortest-arc spherical interpolation; t broadcasts against the batch shape.

    Where sin θ < 1e-6, or the endpoints' |dot| exceeds `nlerp_above`, it is normalised lerp.
    """
    if np.ndim(a) == 1 and np.ndim(b) == 1 and np.ndim(t) == 0:
        one = float(np.asarray(t, np.float64))
        return _slerp_one(np.asarray(a, np.float64), np.asarray(b, np.float64), one, nlerp_above)
    a, b = normalize(a), normalize(b)
    dot = (a * b).sum(-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.minimum(np.abs(dot), 1.0)
    t = _f64(t)
    if t.ndim > 0 and t.shape[-1] != 1:
        t = t[..., None]
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    near = (sin_theta < 1e-6) | (dot > nlerp_above)
    safe = np.maximum(sin_theta, _EPS)
    wa = np.where(near, 1 - t, np.sin((1 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(wa * a + wb * b)


def _slerp_one(a: np.ndarray, b: np.ndarray, t: float, nlerp_above: float) -> np.ndarray:
    """`quat_slerp` of one pair in scalar maths: the frame assembler interpolates one tracker at
    a time, where numpy's per-call cost on 4-vectors would be most of the work."""
    a = a / max(math.sqrt(float(a @ a)), _EPS)
    b = b / max(math.sqrt(float(b @ b)), _EPS)
    dot = float(a @ b)
    if dot < 0.0:
        b, dot = -b, -dot
    dot = min(dot, 1.0)
    theta = math.acos(dot)
    sin_theta = math.sin(theta)
    if sin_theta < 1e-6 or dot > nlerp_above:
        wa, wb = 1.0 - t, t
    else:
        wa, wb = math.sin((1.0 - t) * theta) / sin_theta, math.sin(t * theta) / sin_theta
    q = wa * a + wb * b
    return q / max(math.sqrt(float(q @ q)), _EPS)


def quat_mul_floats(a: Quat, b: Quat) -> Quat:
    """`quat_mul` on plain floats: one sample at a time, numpy's per-call cost would dominate."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


# --- matrices, axis-angle, 6D ------------------------------------------------------------------


def axis_angle_to_matrix(aa: ArrayLike) -> np.ndarray:
    return quat_to_matrix(axis_angle_to_quat(aa))


def matrix_to_axis_angle(m: ArrayLike) -> np.ndarray:
    return quat_to_axis_angle(matrix_to_quat(m))


def rot6d_to_matrix(d6: ArrayLike) -> np.ndarray:
    """Gram-Schmidt on the two stored columns; the third is their cross product."""
    d6 = _f64(d6)
    c1, c2 = d6[..., :3], d6[..., 3:6]
    b1 = normalize(c1)
    b2 = normalize(c2 - (b1 * c2).sum(-1, keepdims=True) * b1)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_rot6d(m: ArrayLike) -> np.ndarray:
    m = _f64(m)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], axis=-1)


def quat_to_rot6d(q: ArrayLike) -> np.ndarray:
    return matrix_to_rot6d(quat_to_matrix(q))


def rot6d_to_quat(d6: ArrayLike) -> np.ndarray:
    return matrix_to_quat(rot6d_to_matrix(d6))


def yaw_matrix(yaw: ArrayLike) -> np.ndarray:
    """Rotation about +Y by `yaw` radians: (...) → (..., 3, 3); it turns +Z towards +X."""
    return _axis_matrix(_f64(yaw), "Y")


def rodrigues(axis: ArrayLike, angle: ArrayLike) -> np.ndarray:
    """Rotations (..., 3, 3) by `angle` (...) about unit `axis` (..., 3): I + sin K + (1 − cos) K².

    For callers that hold axis and angle apart (the IK passes); `axis_angle_to_matrix` is the
    general conversion.
    """
    axis, angle = _f64(axis), _f64(angle)
    skew = (axis @ _SKEW).reshape(*axis.shape[:-1], 3, 3)
    sin, cos = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return _EYE + sin * skew + (1.0 - cos) * (skew @ skew)


def swing(u: ArrayLike, v: ArrayLike) -> np.ndarray:
    """Smallest rotations (..., 3, 3) taking directions u to v, by `rodrigues`; the identity for
    (anti)parallel pairs, whose axis is undefined (unlike `rotation_between`'s half turn).

    u and v need not be unit; few numpy calls, since the IK passes run it on a few rows per frame.
    """
    u, v = _f64(u), _f64(v)
    axis = ((u @ _SKEW).reshape(*u.shape[:-1], 3, 3) @ v[..., None])[..., 0]
    sin = np.sqrt((axis[..., None, :] @ axis[..., :, None])[..., 0, 0])
    cos = (u[..., None, :] @ v[..., :, None])[..., 0, 0]  # both scaled by |u||v|
    angle = np.where(sin <= 1e-12 * np.abs(cos), 0.0, np.arctan2(sin, cos))
    return rodrigues(axis / np.maximum(sin, _EPS)[..., None], angle)


def orthonormalize(m: ArrayLike) -> np.ndarray:
    """Nearest rotation matrix (SVD projection, determinant forced to +1)."""
    u, _, vh = np.linalg.svd(_f64(m))
    fix = np.ones(u.shape[:-1])
    fix[..., 2] = np.linalg.det(u @ vh)
    return (u * fix[..., None, :]) @ vh


def geodesic_angle(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Angle (radians) of a^T b, from the matrices; stable near 0 and π via atan2."""
    r = np.swapaxes(_f64(a), -1, -2) @ _f64(b)
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    skew = np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
    )
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (tr - 1.0))


def rotation_between(u: ArrayLike, v: ArrayLike) -> np.ndarray:
    """Smallest rotation matrix taking direction u to direction v (antiparallel handled)."""
    u, v = normalize(u), normalize(v)
    axis = np.cross(u, v)
    w = 1.0 + (u * v).sum(-1, keepdims=True)
    # Antiparallel: rotate π about any axis orthogonal to u.
    ortho = np.cross(u, np.array([1.0, 0.0, 0.0]))
    ortho2 = np.cross(u, np.array([0.0, 1.0, 0.0]))
    ortho = np.where(_norm(ortho) < 1e-6, ortho2, ortho)
    # Degenerate when the quaternion (u × v, 1 + u·v) nearly vanishes: see `model.rotations`.
    size = np.sqrt(np.square(axis).sum(-1, keepdims=True) + np.square(w))
    anti = size < np.finfo(np.float64).eps ** 0.5
    q = np.where(
        anti,
        np.concatenate([normalize(ortho), np.zeros_like(w)], -1),
        np.concatenate([axis, w], -1),
    )
    return quat_to_matrix(q)


# --- Euler angles (mocap readers) ----------------------------------------------------------------


def euler_to_matrix(angles_deg: ArrayLike, order: str) -> np.ndarray:
    """Intrinsic rotations in the given axis order (BVH/ASF style: R = R_a0 @ R_a1 @ R_a2)."""
    angles = np.deg2rad(_f64(angles_deg))
    out = np.broadcast_to(np.eye(3), (*angles.shape[:-1], 3, 3)).copy()
    for i, axis in enumerate(order.upper()):
        out = out @ _axis_matrix(angles[..., i], axis)
    return out


def matrix_to_euler_zxy(m: ArrayLike) -> np.ndarray:
    """Degrees (z, x, y) with m = Rz(z) · Rx(x) · Ry(y), for (..., 3, 3) rotation matrices.

    At x = ±90° only z ± y is defined: y is set to 0 there and z takes the whole rotation.
    """
    m = _f64(m)
    cos_x = np.hypot(m[..., 2, 0], m[..., 2, 2])
    x = np.arctan2(m[..., 2, 1], cos_x)
    locked = cos_x < 1e-9
    z = np.where(
        locked, np.arctan2(m[..., 1, 0], m[..., 0, 0]), np.arctan2(-m[..., 0, 1], m[..., 1, 1])
    )
    y = np.where(locked, 0.0, np.arctan2(-m[..., 2, 0], m[..., 2, 2]))
    return np.rad2deg(np.stack([z, x, y], axis=-1))


def matrix_to_euler_yxz(m: ArrayLike) -> np.ndarray:
    """Degrees (y, x, z) with m = Ry(y) · Rx(x) · Rz(z), for (..., 3, 3) rotation matrices (Unity's
    order). R[1,2] = −sin x, R[0,2] / R[2,2] = tan y, R[1,0] / R[1,1] = tan z.

    At x = ±90° only y ± z is defined: z is set to 0 there and y comes from R[0,0] and R[2,0].
    """
    m = _f64(m)
    sin_x = np.clip(-m[..., 1, 2], -1.0, 1.0)
    x = np.arcsin(sin_x)
    locked = np.abs(sin_x) > 1.0 - 1e-9
    y = np.where(locked, np.arctan2(-m[..., 2, 0], m[..., 0, 0]),
                 np.arctan2(m[..., 0, 2], m[..., 2, 2]))  # fmt: skip
    z = np.where(locked, 0.0, np.arctan2(m[..., 1, 0], m[..., 1, 1]))
    return np.degrees(np.stack([y, x, z], axis=-1))


def _axis_matrix(theta: np.ndarray, axis: str) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(theta), np.ones_like(theta)
    if axis == "X":
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == "Y":
        rows = [c, z, s, z, o, z, -s, z, c]
    elif axis == "Z":
        rows = [c, -s, z, s, c, z, z, z, o]
    else:
        raise ValueError(f"unknown rotation axis {axis!r}; expected X, Y or Z")
    return np.stack(rows, axis=-1).reshape(*theta.shape, 3, 3)
