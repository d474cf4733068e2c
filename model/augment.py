"""Training augmentations for more variety of bodies, motions and tracking: pure functions.

- Mirroring (left ↔ right): the reflection x → −x across the body's sagittal plane (+X is the
  subject's left). Every joint's local rotation becomes M R M with M = diag(−1, 1, 1), the left
  and right joints swap (`MIRROR_JOINTS`), and the root's x is negated. Forward kinematics of the
  mirrored pose is exactly the reflected FK when the rest offsets are symmetric
  (M o_j = o_σ(j)); SMPL's are only nearly so, and the gap at a joint is bounded by the summed
  asymmetry of the offsets on its chain (`mirror_error_bound`).
- Body scale s: FK with offsets × s and root × s is s × FK, so the whole body (bones and root
  path) grows about the floor and the feet stay on it.
- Time warping: a speed factor v resamples the clip at fractional frame indices (rotations
  slerped, the root lerped), so the same 30 Hz window shows a faster or slower motion.
- Tracker noise and dropout, with `replay/convert.py`'s conventions for
  `s2stream data to-recording`: Gaussian position noise (σ m per axis), rotation noise exp(a)
  applied in the tracker's own frame with a ~ N(0, σ²) per axis (σ in degrees), and each sample
  lost with probability p, a lost sample holding the previous one (what the frame assembler
  gives the model).

`Augmentation.draw` takes every per-window random number from the batch's generator, and draws
nothing for an augmentation that is off, so runs without augmentation keep their sequence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.config import TrainConfig
from model.rotations import axis_angle_to_matrix, quat_slerp, quat_to_matrix
from model.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS


def _mirror_joints() -> tuple[int, ...]:
    index = {name: i for i, name in enumerate(JOINT_NAMES)}
    swap = {"left_": "right_", "right_": "left_"}
    out = []
    for name in JOINT_NAMES:
        side = next((s for s in swap if name.startswith(s)), None)
        out.append(index[swap[side] + name[len(side) :]] if side else index[name])
    return tuple(out)


# σ: joint j of the mirrored pose takes the motion of joint σ(j) (left ↔ right, centre fixed).
MIRROR_JOINTS: tuple[int, ...] = _mirror_joints()
_M = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
# M R M for the diagonal M flips the signs of R's entries (i, j) where exactly one index is x.
_SIGNS = torch.outer(_M.diagonal(), _M.diagonal())


def mirror_rotations(local: Tensor) -> Tensor:
    """Local rotations (..., 22, 3, 3), joint 0 global → their mirror image M R_σ(j) M."""
    return local[..., list(MIRROR_JOINTS), :, :] * _SIGNS.to(local)


def mirror_positions(pos: Tensor) -> Tensor:
    """Positions (..., 3) reflected across the plane x = 0."""
    return pos * _M.diagonal().to(pos)


def mirror_offsets(offsets: Tensor) -> Tensor:
    """The rest offsets (22, 3) of the mirror-image skeleton: M o_σ(j)."""
    return mirror_positions(offsets[list(MIRROR_JOINTS)])


def symmetrized_offsets(offsets: Tensor) -> Tensor:
    """The nearest left–right symmetric skeleton: the mean of the offsets and their mirror."""
    return 0.5 * (offsets + mirror_offsets(offsets))


def mirror_error_bound(offsets: Tensor) -> Tensor:
    """(22,) metres: the most that FK of a mirrored pose can differ from the reflected FK at each
    joint, for any pose — the summed asymmetry |o_j − M o_σ(j)| along the joint's chain (each
    offset enters the positions through a rotation, which keeps its length)."""
    gap = (offsets - mirror_offsets(offsets)).norm(dim=-1)
    gap[0] = 0.0  # the root's rest offset is not used by FK
    bound = torch.zeros(NUM_JOINTS, dtype=offsets.dtype)
    for j in range(1, NUM_JOINTS):
        bound[j] = bound[PARENTS[j]] + gap[j]
    return bound


def interpolate_frames(
    quat0: Tensor, quat1: Tensor, root0: Tensor, root1: Tensor, alpha: Tensor
) -> tuple[Tensor, Tensor]:
    """Poses between two frames: rotations given as quaternions (..., J, 4), slerped and
    returned as matrices (..., J, 3, 3); roots (..., 3) lerped; at alpha (...) in [0, 1]."""
    a = alpha.to(root0)
    q = quat_slerp(quat0, quat1, a[..., None, None])
    return quat_to_matrix(q), root0 + a[..., None] * (root1 - root0)


def warp_times(
    first: np.ndarray, real: np.ndarray, length: np.ndarray, window: int, speed: np.ndarray
) -> np.ndarray:
    """Fractional frame indices (B, window) within each clip for a window whose real frames start
    at `first` (the `window − real` leading frames repeat that one, as padding does), played at
    `speed`. A speed-up reaches no further than the clip's end: the speed is capped where the
    clip is too short, and the start moved back where the window would run past its end."""
    span = np.maximum(real - 1, 1).astype(np.float64)
    v = np.minimum(speed, np.maximum(1.0, (length - 1) / span))
    start = np.clip(np.minimum(first, length - 1 - (real - 1) * v), 0.0, None)
    lead = (window - real)[:, None]
    step = np.maximum(np.arange(window)[None] - lead, 0)
    return np.minimum(start[:, None] + step * v[:, None], (length - 1)[:, None])


def scale_body(positions: Tensor, scale: Tensor) -> Tensor:
    """FK positions (B, ..., 3) of a body s = scale (B,) times as large: s × p, exactly what FK
    with offsets × s and root × s gives."""
    return positions * scale.to(positions).reshape(-1, *([1] * (positions.dim() - 1)))


def tracker_noise(
    rot: Tensor, pos: Tensor, rng: np.random.Generator, pos_sigma_m: float, rot_sigma_deg: float
) -> tuple[Tensor, Tensor]:
    """Tracker rotations (..., 3, 3) and positions (..., 3) with Gaussian noise (either σ may be
    0: nothing is drawn for it)."""
    if pos_sigma_m > 0:
        pos = pos + torch.from_numpy(rng.normal(scale=pos_sigma_m, size=pos.shape)).to(pos)
    if rot_sigma_deg > 0:
        aa = rng.normal(scale=math.radians(rot_sigma_deg), size=pos.shape)
        rot = rot @ axis_angle_to_matrix(torch.from_numpy(aa).to(rot))
    return rot, pos


def hold_dropped(rot: Tensor, pos: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
    """Tracker poses (B, N, K, 3, 3), (B, N, K, 3) where each sample with keep (B, N, K) False
    holds the last kept one before it (the first frame is always kept)."""
    keep = keep.clone()
    keep[:, 0] = True
    frame = torch.arange(keep.shape[1]).reshape(1, -1, 1).expand_as(keep)
    last = torch.where(keep, frame, torch.zeros_like(frame)).cummax(dim=1).values
    held_pos = pos.gather(1, last[..., None].expand_as(pos))
    held_rot = rot.gather(1, last[..., None, None].expand_as(rot))
    return held_rot, held_pos


@dataclass(frozen=True)
class WindowDraws:
    """Per-window random choices (B,); None where that augmentation is off."""

    mirror: np.ndarray | None = None
    scale: np.ndarray | None = None
    speed: np.ndarray | None = None


@dataclass(frozen=True)
class Augmentation:
    """What a training batch is augmented with (every field at its default: nothing).

    mirror: probability a window is mirrored; scale / speed: (min, max) ranges, s uniform and
    the speed log-uniform (so ×0.8 and ×1.25 are equally likely); the tracker noise and dropout
    as `replay.convert.ConvertOptions` has them."""

    mirror: float = 0.0
    scale: tuple[float, float] = (1.0, 1.0)
    speed: tuple[float, float] = (1.0, 1.0)
    pos_noise_m: float = 0.0
    rot_noise_deg: float = 0.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.mirror <= 1.0:
            raise ValueError(f"mirror probability must be in [0, 1], got {self.mirror}")
        for name in ("scale", "speed"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"{name} range must satisfy 0 < min <= max, got ({lo}, {hi})")
        if self.pos_noise_m < 0 or self.rot_noise_deg < 0:
            raise ValueError("tracker noise must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"tracker dropout must be in [0, 1), got {self.dropout}")

    @classmethod
    def from_train(cls, tc: TrainConfig) -> Augmentation:
        return cls(
            mirror=tc.mirror,
            scale=(tc.body_scale_min, tc.body_scale_max),
            speed=(tc.speed_min, tc.speed_max),
            pos_noise_m=tc.tracker_pos_noise_m,
            rot_noise_deg=tc.tracker_rot_noise_deg,
            dropout=tc.tracker_dropout,
        )

    @property
    def active(self) -> bool:
        return self != Augmentation()

    @property
    def trackers(self) -> bool:
        return self.pos_noise_m > 0 or self.rot_noise_deg > 0 or self.dropout > 0

    def draw(self, rng: np.random.Generator, b: int) -> WindowDraws:
        """The per-window choices of `b` windows (mirror, then scale, then speed)."""
        mirror = rng.random(b) < self.mirror if self.mirror > 0 else None
        scale = rng.uniform(*self.scale, b) if self.scale != (1.0, 1.0) else None
        speed = None
        if self.speed != (1.0, 1.0):
            speed = np.exp(rng.uniform(math.log(self.speed[0]), math.log(self.speed[1]), b))
        return WindowDraws(mirror=mirror, scale=scale, speed=speed)

    def corrupt_trackers(
        self, rot: Tensor, pos: Tensor, rng: np.random.Generator
    ) -> tuple[Tensor, Tensor]:
        """Tracker poses (B, N, K, 3, 3), (B, N, K, 3) with noise, then dropouts (held)."""
        rot, pos = tracker_noise(rot, pos, rng, self.pos_noise_m, self.rot_noise_deg)
        if self.dropout > 0:
            keep = torch.from_numpy(rng.random(pos.shape[:-1]) >= self.dropout)
            rot, pos = hold_dropped(rot, pos, keep)
        return rot, pos


# The augmentations of the fine-tuning recipe (docs/training.md, "Fine-tuning for other
# people"), as `--set` overrides.
RECIPE = (
    "train.mirror=0.5",
    "train.body_scale_min=0.85",
    "train.body_scale_max=1.15",
    "train.speed_min=0.8",
    "train.speed_max=1.25",
    "train.tracker_pos_noise_m=0.005",
    "train.tracker_rot_noise_deg=2",
    "train.tracker_dropout=0.02",
)
