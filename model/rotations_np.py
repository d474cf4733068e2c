"""Numpy front end to `model.rotations`: same names, float64 in, float64 out.

The maths lives once, in torch; these wrappers only convert arrays so that drivers, data tools and
metrics can stay in numpy.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from model import rotations as _rot


def _wrap(fn: Callable[..., torch.Tensor]) -> Callable[..., np.ndarray]:
    def inner(*args: Any) -> np.ndarray:
        targs = [
            torch.from_numpy(np.asarray(a, dtype=np.float64)) if not isinstance(a, float) else a
            for a in args
        ]
        with torch.no_grad():
            return fn(*targs).numpy()

    inner.__name__ = fn.__name__
    inner.__doc__ = fn.__doc__
    return inner


quat_normalize = _wrap(_rot.quat_normalize)
quat_conj = _wrap(_rot.quat_conj)
quat_mul = _wrap(_rot.quat_mul)
quat_rotate = _wrap(_rot.quat_rotate)
quat_to_matrix = _wrap(_rot.quat_to_matrix)
matrix_to_quat = _wrap(_rot.matrix_to_quat)
quat_to_axis_angle = _wrap(_rot.quat_to_axis_angle)
axis_angle_to_quat = _wrap(_rot.axis_angle_to_quat)
quat_slerp = _wrap(_rot.quat_slerp)
axis_angle_to_matrix = _wrap(_rot.axis_angle_to_matrix)
matrix_to_axis_angle = _wrap(_rot.matrix_to_axis_angle)
rot6d_to_matrix = _wrap(_rot.rot6d_to_matrix)
matrix_to_rot6d = _wrap(_rot.matrix_to_rot6d)
quat_to_rot6d = _wrap(_rot.quat_to_rot6d)
rot6d_to_quat = _wrap(_rot.rot6d_to_quat)
orthonormalize = _wrap(_rot.orthonormalize)
geodesic_angle = _wrap(_rot.geodesic_angle)
rotation_between = _wrap(_rot.rotation_between)


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic rotations in the given axis order (BVH/ASF style: R = R_a0 @ R_a1 @ R_a2)."""
    angles = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    out = np.broadcast_to(np.eye(3), (*angles.shape[:-1], 3, 3)).copy()
    for i, axis in enumerate(order.upper()):
        out = out @ _axis_matrix(angles[..., i], axis)
    return out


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
