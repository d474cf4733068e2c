"""`Batch`: one training/evaluation batch of windows, everything in the WINDOW frame.

The window frame is the one `model.signals.normalize_window` produces (the head's horizontal
position at the window's first frame at the origin, optionally its yaw removed). The body's rest
offsets are not per batch: they are a buffer of the model; a body-scale augmented batch records
each window's scale (its joints are on the model's skeleton × scale).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from model.config import FEATURE_DIM, MOTION_DIM
from model.signals import HEIGHT_COLUMNS
from model.skeleton import NUM_JOINTS


@dataclass
class Batch:
    """features (B,N,54) tracker signal; motion (B,N,132) target local rot6d, joint 0 global;
    joints (B,N,22,3) target positions; root (B,N,3) pelvis positions; scene_points (B,P,3) or
    None (cropped and normalised like the trackers); mask (B,N) bool, True on valid frames;
    world_dy (B,) or None: the vertical world offset each window was drawn with (augmentation);
    scale (B,) or None (all 1): each window's body scale — joints and root are FK of motion on
    the rest offsets × scale, while motion, scale-free, is what the model's losses compare."""

    features: Tensor
    motion: Tensor
    joints: Tensor
    root: Tensor
    scene_points: Tensor | None
    mask: Tensor
    world_dy: Tensor | None = None
    scale: Tensor | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def batch_size(self) -> int:
        return int(self.features.shape[0])

    @property
    def window(self) -> int:
        return int(self.features.shape[1])

    def validate(self) -> None:
        """Raise ValueError naming the field whose shape or dtype is wrong."""
        b, n = self.features.shape[:2] if self.features.dim() == 3 else (-1, -1)
        expected: dict[str, tuple[int, ...]] = {
            "features": (b, n, FEATURE_DIM),
            "motion": (b, n, MOTION_DIM),
            "joints": (b, n, NUM_JOINTS, 3),
            "root": (b, n, 3),
            "mask": (b, n),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape or b < 0:
                raise ValueError(f"Batch.{name}: expected shape {shape}, got {got}")
        if self.mask.dtype != torch.bool:
            raise ValueError(f"Batch.mask: expected dtype bool, got {self.mask.dtype}")
        sp = self.scene_points
        if sp is not None and (sp.dim() != 3 or sp.shape[0] != b or sp.shape[2] != 3):
            got = tuple(sp.shape)
            raise ValueError(f"Batch.scene_points: expected shape ({b}, P, 3), got {got}")
        dy = self.world_dy
        if dy is not None and tuple(dy.shape) != (b,):
            raise ValueError(f"Batch.world_dy: expected shape ({b},), got {tuple(dy.shape)}")
        s = self.scale
        if s is not None and tuple(s.shape) != (b,):
            raise ValueError(f"Batch.scale: expected shape ({b},), got {tuple(s.shape)}")

    def without_world_offset(self, rows: Tensor) -> Batch:
        """A copy with the vertical world offset taken back out of `rows` (B,) bool: their
        trackers, joints and scene at the captured height, as the floor anchor gives the sampler."""
        if self.world_dy is None:
            return self
        dy = torch.where(rows, self.world_dy, torch.zeros_like(self.world_dy))
        features = self.features.clone()
        features[..., list(HEIGHT_COLUMNS)] -= dy[:, None, None]
        joints, root = self.joints.clone(), self.root.clone()
        joints[..., 1] -= dy[:, None, None]
        root[..., 1] -= dy[:, None]
        sp = self.scene_points
        if sp is not None:
            sp = sp.clone()
            sp[..., 1] -= dy[:, None]
        return Batch(
            features, self.motion, joints, root, sp, self.mask, self.world_dy - dy, self.scale
        )

    def to(self, device: torch.device | str) -> Batch:
        sp = self.scene_points
        return Batch(
            features=self.features.to(device),
            motion=self.motion.to(device),
            joints=self.joints.to(device),
            root=self.root.to(device),
            scene_points=None if sp is None else sp.to(device),
            mask=self.mask.to(device),
            world_dy=None if self.world_dy is None else self.world_dy.to(device),
            scale=None if self.scale is None else self.scale.to(device),
        )

    @staticmethod
    def collate(items: list[Batch]) -> Batch:
        """Concatenate batches along B (scene points must be all present or all absent)."""
        if not items:
            raise ValueError("Batch.collate: no items")
        with_scene = [it.scene_points is not None for it in items]
        if any(with_scene) and not all(with_scene):
            raise ValueError("Batch.collate: some items have scene_points and some do not")
        scene = (
            torch.cat([it.scene_points for it in items if it.scene_points is not None])
            if all(with_scene)
            else None
        )
        return Batch(
            features=torch.cat([it.features for it in items]),
            motion=torch.cat([it.motion for it in items]),
            joints=torch.cat([it.joints for it in items]),
            root=torch.cat([it.root for it in items]),
            scene_points=scene,
            mask=torch.cat([it.mask for it in items]),
            world_dy=(
                torch.cat([it.world_dy for it in items if it.world_dy is not None])
                if all(it.world_dy is not None for it in items)
                else None
            ),
            scale=_collate_scale(items),
        )


def _collate_scale(items: list[Batch]) -> Tensor | None:
    """The windows' scales, 1 for items without one; None when no item has one."""
    ref = next((it.scale for it in items if it.scale is not None), None)
    if ref is None:
        return None
    scales = [ref.new_ones(it.batch_size) if it.scale is None else it.scale for it in items]
    return torch.cat(scales)
