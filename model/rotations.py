"""Rotation conversions in torch (differentiable, any leading batch shape).

Conventions (fixed by the design): quaternions are (x, y, z, w); 6D rotations are the first two
COLUMNS of the matrix concatenated (c1, c2); matrices act on column vectors (v' = R v).

Every function accepts non-normalised input (quaternions are normalised, 6D goes through
Gram-Schmidt) and stays finite near 0° and 180°. Numpy callers use `model.rotations_np`.
"""

from __future__ import annotations

import torch
from torch import Tensor

_EPS = 1e-12


def normalize(v: Tensor, dim: int = -1) -> Tensor:
    return v / v.norm(dim=dim, keepdim=True).clamp_min(_EPS)


# --- quaternions -----------------------------------------------------------------------------


def quat_normalize(q: Tensor) -> Tensor:
    """Unit quaternion with w >= 0 (one representative of q and -q)."""
    q = normalize(q)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quat_conj(q: Tensor) -> Tensor:
    return torch.cat([-q[..., :3], q[..., 3:]], dim=-1)


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + torch.linalg.cross(av, bv, dim=-1)
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors v (..., 3) by quaternions q (..., 4)."""
    q = normalize(q)
    qv, qw = q[..., :3], q[..., 3:]
    t = 2.0 * torch.linalg.cross(qv, v, dim=-1)
    return v + qw * t + torch.linalg.cross(qv, t, dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    q = normalize(q)
    x, y, z, w = q.unbind(-1)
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
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Tensor) -> Tensor:
    """Shepperd's method: pick the largest of 4 candidate pivots, so it is exact near 180°."""
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # Candidate i is built from 4*q_i^2 = pivot_i; rows are (x, y, z, w) * 4 * q_i.
    cands = torch.stack(
        [
            torch.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], -1),
            torch.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], -1),
            torch.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], -1),
            torch.stack([m21 - m12, m02 - m20, m10 - m01, 1 + tr], -1),
        ],
        dim=-2,
    )
    pivots = torch.stack(
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + tr], -1
    )
    best = pivots.argmax(dim=-1, keepdim=True)
    q = torch.gather(cands, -2, best.unsqueeze(-1).expand(*best.shape, 4)).squeeze(-2)
    return quat_normalize(q)


def quat_to_axis_angle(q: Tensor) -> Tensor:
    q = quat_normalize(q)
    v, w = q[..., :3], q[..., 3:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, w)
    # angle / s -> 2 / w as s -> 0; the series keeps gradients finite at the identity.
    small = s < 1e-6
    factor = torch.where(small, 2.0 / w.clamp_min(_EPS), angle / s.clamp_min(_EPS))
    return v * factor


def axis_angle_to_quat(aa: Tensor) -> Tensor:
    angle = aa.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    small = angle < 1e-6
    # sin(half)/angle -> 1/2 - angle^2/48 near zero.
    k = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / angle.clamp_min(_EPS))
    return torch.cat([aa * k, torch.cos(half)], dim=-1)


def quat_slerp(a: Tensor, b: Tensor, t: Tensor | float, nlerp_above: float = 1.0) -> Tensor:
    """Shortest-arc spherical interpolation; t broadcasts against the batch shape.

    Where sin θ < 1e-6, or the endpoints' |dot| exceeds `nlerp_above`, it is normalised lerp.
    """
    a, b = normalize(a), normalize(b)
    dot = (a * b).sum(-1, keepdim=True)
    b = torch.where(dot < 0, -b, b)
    dot = dot.abs().clamp(max=1.0)
    t = torch.as_tensor(t, dtype=a.dtype, device=a.device)
    if t.dim() > 0 and t.shape[-1] != 1:
        t = t.unsqueeze(-1)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = (sin_theta < 1e-6) | (dot > nlerp_above)
    wa = torch.where(near, 1 - t, torch.sin((1 - t) * theta) / sin_theta.clamp_min(_EPS))
    wb = torch.where(near, t, torch.sin(t * theta) / sin_theta.clamp_min(_EPS))
    return normalize(wa * a + wb * b)


# --- matrices, axis-angle, 6D ------------------------------------------------------------------


def axis_angle_to_matrix(aa: Tensor) -> Tensor:
    return quat_to_matrix(axis_angle_to_quat(aa))


def matrix_to_axis_angle(m: Tensor) -> Tensor:
    return quat_to_axis_angle(matrix_to_quat(m))


def rot6d_to_matrix(d6: Tensor) -> Tensor:
    """Gram-Schmidt on the two stored columns; the third is their cross product."""
    c1, c2 = d6[..., :3], d6[..., 3:6]
    b1 = normalize(c1)
    b2 = normalize(c2 - (b1 * c2).sum(-1, keepdim=True) * b1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(m: Tensor) -> Tensor:
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def quat_to_rot6d(q: Tensor) -> Tensor:
    return matrix_to_rot6d(quat_to_matrix(q))


def rot6d_to_quat(d6: Tensor) -> Tensor:
    return matrix_to_quat(rot6d_to_matrix(d6))


def yaw_matrix(yaw: Tensor) -> Tensor:
    """Rotation about +Y by `yaw` radians: (...) → (..., 3, 3); it turns +Z towards +X."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    rows = [c, z, s, z, o, z, -s, z, c]
    return torch.stack(rows, dim=-1).reshape(*yaw.shape, 3, 3)


def orthonormalize(m: Tensor) -> Tensor:
    """Nearest rotation matrix (SVD projection, determinant forced to +1)."""
    u, _, vh = torch.linalg.svd(m)
    d = torch.det(u @ vh)
    fix = torch.ones_like(m[..., 0, :])
    fix[..., 2] = d
    return u @ torch.diag_embed(fix) @ vh


def geodesic_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle (radians) of a^T b, from the matrices; stable near 0 and π via atan2."""
    r = a.transpose(-1, -2) @ b
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    skew = torch.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
    )
    return torch.atan2(0.5 * skew.norm(dim=-1), 0.5 * (tr - 1.0))


def rotation_between(u: Tensor, v: Tensor) -> Tensor:
    """Smallest rotation matrix taking direction u to direction v (antiparallel handled)."""
    u, v = normalize(u), normalize(v)
    axis = torch.linalg.cross(u, v, dim=-1)
    w = 1.0 + (u * v).sum(-1, keepdim=True)
    # Antiparallel: rotate π about any axis orthogonal to u.
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=u.dtype, device=u.device).expand_as(u)
    ey = torch.tensor([0.0, 1.0, 0.0], dtype=u.dtype, device=u.device).expand_as(u)
    ortho = torch.linalg.cross(u, ex, dim=-1)
    ortho2 = torch.linalg.cross(u, ey, dim=-1)
    ortho = torch.where(ortho.norm(dim=-1, keepdim=True) < 1e-6, ortho2, ortho)
    # Degenerate when the quaternion (u × v, 1 + u·v) nearly vanishes: its norm is about the
    # angle from antiparallel, and below √eps rounding decides its direction (v = −u exactly can
    # leave 1 + u·v = eps and u × v = 0). Those pairs get π about an axis orthogonal to u.
    size = (axis.square().sum(-1, keepdim=True) + w.square()).sqrt()
    anti = size < torch.finfo(w.dtype).eps ** 0.5
    q = torch.where(
        anti, torch.cat([normalize(ortho), torch.zeros_like(w)], -1), torch.cat([axis, w], -1)
    )
    return quat_to_matrix(q)
