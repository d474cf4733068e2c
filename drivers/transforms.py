"""Tracking-space → world transforms applied to every sample (docs/protocol.md §1 and §5).

A source's `SourceTransform` is a basis change (a preset: `identity`, `unity`, `zup`) followed by
a rigid tracking→scene transform (rotation + translation, set per session or by calibration).
The basis matrix B may be a reflection (`unity`); a rotation R measured in the source basis becomes
B R Bᵀ in world, which is again a proper rotation, and a position p becomes B p.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from model.rotations_np import Quat, matrix_to_quat, quat_mul_floats, quat_to_matrix

PRESETS: dict[str, np.ndarray] = {
    # Right-handed Y-up already (OpenXR stage space).
    "identity": np.eye(3),
    # Unity: left-handed Y-up; mirroring Z makes it right-handed.
    "unity": np.diag([1.0, 1.0, -1.0]),
    # Right-handed Z-up: rotate −90° about X, so +Z (up) → +Y and +Y (forward) → −Z.
    "zup": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}


def preset_matrix(name: str) -> np.ndarray:
    try:
        return PRESETS[name].copy()
    except KeyError:
        raise ValueError(
            f"unknown transform preset {name!r}; accepted: {', '.join(PRESETS)}"
        ) from None


@dataclass(frozen=True)
class RigidTransform:
    """Tracking → scene: x_scene = R x + t (R from the unit quaternion `rotation`, x, y, z, w)."""

    rotation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        q = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        if (
            q.shape != (4,)
            or t.shape != (3,)
            or not np.all(np.isfinite(q))
            or not np.all(np.isfinite(t))
        ):
            raise ValueError("rigid transform needs a finite rotation [4] and translation [3]")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"rigid transform rotation must be a unit quaternion, norm {n:.4f}")

    @property
    def matrix(self) -> np.ndarray:
        return quat_to_matrix(self.rotation)  # normalises

    @classmethod
    def from_dict(cls, data: Mapping[str, Sequence[float]]) -> RigidTransform:
        unknown = set(data) - {"rotation", "translation"}
        if unknown:
            raise ValueError(
                f"unknown rigid transform keys {sorted(unknown)}; accepted: rotation, translation"
            )
        rot = tuple(float(v) for v in data.get("rotation", (0.0, 0.0, 0.0, 1.0)))
        trans = tuple(float(v) for v in data.get("translation", (0.0, 0.0, 0.0)))
        if len(rot) != 4 or len(trans) != 3:
            raise ValueError(
                "rigid transform needs rotation [x, y, z, w] and translation [x, y, z]"
            )
        return cls((rot[0], rot[1], rot[2], rot[3]), (trans[0], trans[1], trans[2]))

    def to_dict(self) -> dict[str, list[float]]:
        return {"rotation": list(self.rotation), "translation": list(self.translation)}


Vec3 = tuple[float, float, float]


def _as_quat(q: np.ndarray) -> Quat:
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


@dataclass(frozen=True)
class SourceTransform:
    """Preset basis change, then the tracking→scene rigid transform.

    Per sample this runs in plain float arithmetic (it is on every source's hot path): positions
    by the precomputed matrix R_scene·B, orientations by quaternions. An improper basis B = −P
    (the `unity` mirror) conjugates a rotation exactly as the proper P does, since
    (−P) R (−P)ᵀ = P R Pᵀ, so orientation = q_scene ⊗ q_P ⊗ q ⊗ q_P⁻¹.
    """

    preset: str = "identity"
    scene: RigidTransform = field(default_factory=RigidTransform)
    _linear: tuple[Vec3, Vec3, Vec3] = field(init=False, repr=False, compare=False)
    _left: Quat = field(init=False, repr=False, compare=False)
    _right: Quat = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        basis = preset_matrix(self.preset)  # validates the name early
        rot_s = self.scene.matrix
        proper = basis if np.linalg.det(basis) > 0 else -basis
        qp, qs = _as_quat(matrix_to_quat(proper)), _as_quat(matrix_to_quat(rot_s))
        lin = rot_s @ basis
        object.__setattr__(self, "_linear", tuple(tuple(float(v) for v in row) for row in lin))
        object.__setattr__(self, "_left", quat_mul_floats(qs, qp))
        object.__setattr__(self, "_right", (-qp[0], -qp[1], -qp[2], qp[3]))

    def with_scene(self, scene: RigidTransform) -> SourceTransform:
        return SourceTransform(self.preset, scene)

    def apply_floats(self, position: Vec3, orientation: Quat) -> tuple[Vec3, Quat]:
        """Fast path: (position, unit quaternion x, y, z, w) as floats → world, w ≥ 0."""
        (a, b, c), (d, e, f), (g, h, i) = self._linear
        x, y, z = position
        tx, ty, tz = self.scene.translation
        pos = (a * x + b * y + c * z + tx, d * x + e * y + f * z + ty, g * x + h * y + i * z + tz)
        q = quat_mul_floats(quat_mul_floats(self._left, orientation), self._right)
        if q[3] < 0:
            q = (-q[0], -q[1], -q[2], -q[3])
        return pos, q

    def apply(self, position: np.ndarray, orientation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), unit quaternion (4,)) in tracking space → world, as arrays."""
        p = (float(position[0]), float(position[1]), float(position[2]))
        pos, ori = self.apply_floats(p, _as_quat(np.asarray(orientation)))
        return np.array(pos), np.array(ori)
