"""`SmplClip`: a motion on the SMPL-22 skeleton, the common currency of data tools and training.

Stored as `.npz` (see `save`/`load`): local rotations as quaternions (x, y, z, w), root translation
(pelvis position in world, metres, +Y up), global joint positions, tracker poses, fps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model import rotations_np as rot
from model.skeleton import NUM_JOINTS, TRACKER_JOINTS, forward_kinematics_np


@dataclass
class SmplClip:
    """local_quat: (T, 22, 4); root_translation: (T, 3); offsets: (22, 3) rest offsets used."""

    local_quat: np.ndarray
    root_translation: np.ndarray
    offsets: np.ndarray
    fps: float
    name: str = ""
    meta: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = self.local_quat.shape[0]
        if self.local_quat.shape != (t, NUM_JOINTS, 4):
            raise ValueError(f"local_quat must be (T, 22, 4), got {self.local_quat.shape}")
        if self.root_translation.shape != (t, 3):
            raise ValueError(f"root_translation must be (T, 3), got {self.root_translation.shape}")
        if not (np.isfinite(self.local_quat).all() and np.isfinite(self.root_translation).all()):
            raise ValueError(f"clip {self.name!r} has non-finite values")

    @property
    def num_frames(self) -> int:
        return int(self.local_quat.shape[0])

    @property
    def local_matrix(self) -> np.ndarray:
        return rot.quat_to_matrix(self.local_quat)

    def fk(self) -> tuple[np.ndarray, np.ndarray]:
        """Global rotations (T, 22, 3, 3) and joint positions (T, 22, 3)."""
        return forward_kinematics_np(self.local_matrix, self.root_translation, self.offsets)

    def tracker_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Head, left wrist, right wrist: positions (T, 3, 3) and quaternions (T, 3, 4)."""
        g_rot, g_pos = self.fk()
        idx = list(TRACKER_JOINTS)
        return g_pos[:, idx], rot.matrix_to_quat(g_rot[:, idx])

    def save(self, path: str | Path) -> None:
        _, g_pos = self.fk()
        tpos, tquat = self.tracker_poses()
        np.savez_compressed(
            path,
            local_quat=self.local_quat.astype(np.float32),
            root_translation=self.root_translation.astype(np.float32),
            joints=g_pos.astype(np.float32),
            offsets=self.offsets.astype(np.float64),
            tracker_positions=tpos.astype(np.float32),
            tracker_quat=tquat.astype(np.float32),
            fps=np.float64(self.fps),
            name=np.str_(self.name),
            meta_keys=np.array(list(self.meta.keys()), dtype=np.str_),
            meta_values=np.array(list(self.meta.values()), dtype=np.str_),
        )

    @classmethod
    def load(cls, path: str | Path) -> SmplClip:
        with np.load(path, allow_pickle=False) as z:
            missing = {"local_quat", "root_translation", "offsets", "fps"} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not an s2stream clip, missing keys {sorted(missing)}")
            meta = (
                dict(zip(z["meta_keys"].tolist(), z["meta_values"].tolist(), strict=True))
                if "meta_keys" in z
                else {}
            )
            return cls(
                local_quat=z["local_quat"].astype(np.float64),
                root_translation=z["root_translation"].astype(np.float64),
                offsets=z["offsets"].astype(np.float64),
                fps=float(z["fps"]),
                name=str(z["name"]) if "name" in z else Path(path).stem,
                meta=meta,
            )
