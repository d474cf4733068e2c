"""The tracker signal: per-frame features of K rigid trackers, window normalisation, windowing.

Everything here is torch, differentiable, and accepts any leading batch shape, so the same code
builds the model's condition from real trackers (head, wrists) and, for phase guidance, the same
construction from generated joints (pelvis, ankles).

Feature layout (`tracker_features`), per frame, tracker k in input order, 18 numbers each:

    [ R_t 6D (6) | R_{t-1}^T R_t 6D (6) | p_t (3) | (p_t - p_{t-1}) * fps (3) ]

6D is the first two columns of the matrix (c1, c2), as everywhere in the project. Frame 0 has no
predecessor: its rotation velocity is the identity and its linear velocity is zero (a tracker at
rest), so a window's first frame is still a valid input.

Window normalisation (`normalize_window`) makes the model translation-invariant on the floor: the
head's horizontal (x, z) position at the window's first frame becomes the origin; heights are
measured from a given floor height (the scene's floor, `SamplerConfig.floor_anchor`; world y = 0
without a scene). The heading is kept: rotations are the same in both frames.
`denormalize_positions` maps model outputs back to world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.rotations import matrix_to_rot6d
from model.skeleton import TRACKER_JOINTS

__all__ = [
    "DEFAULT_STRIDE",
    "FEATURES_PER_TRACKER",
    "FEATURE_DIM",
    "HEIGHT_COLUMNS",
    "TRACKER_JOINTS",
    "WINDOW",
    "WindowFrame",
    "denormalize_positions",
    "normalize_positions",
    "normalize_window",
    "sliding_windows",
    "tracker_features",
    "tracker_features_np",
    "trackers_from_fk",
    "window_starts",
]

FEATURES_PER_TRACKER = 18
FEATURE_DIM = FEATURES_PER_TRACKER * len(TRACKER_JOINTS)  # 54
# Each tracker's height (window-frame y) in the signal: rot6d 6, rot-velocity 6, then x, y, z.
HEIGHT_COLUMNS = tuple(FEATURES_PER_TRACKER * k + 13 for k in range(len(TRACKER_JOINTS)))
WINDOW = 120  # frames at the 30 Hz model clock (4 s)
DEFAULT_STRIDE = 30  # frames between window starts (1 s)


# --- features ----------------------------------------------------------------------------------


def tracker_features(global_rot: Tensor, positions: Tensor, fps: float = 30.0) -> Tensor:
    """(..., T, K, 3, 3) global rotations and (..., T, K, 3) positions → (..., T, 18 K)."""
    if global_rot.shape[-2:] != (3, 3) or positions.shape[-1] != 3:
        raise ValueError(
            f"expected rotations (..., T, K, 3, 3) and positions (..., T, K, 3); "
            f"got {tuple(global_rot.shape)} and {tuple(positions.shape)}"
        )
    if global_rot.shape[:-2] != positions.shape[:-1] or positions.dim() < 3:
        raise ValueError(
            f"rotations {tuple(global_rot.shape)} and positions {tuple(positions.shape)} "
            "disagree on the (..., T, K) dimensions"
        )
    rot6d = matrix_to_rot6d(global_rot)
    # Rotation velocity R_{t-1}^T R_t; the first frame repeats itself, giving the identity.
    prev_rot = torch.cat([global_rot[..., :1, :, :, :], global_rot[..., :-1, :, :, :]], dim=-4)
    rot_vel = matrix_to_rot6d(prev_rot.transpose(-1, -2) @ global_rot)
    prev_pos = torch.cat([positions[..., :1, :, :], positions[..., :-1, :, :]], dim=-3)
    lin_vel = (positions - prev_pos) * fps
    per_tracker = torch.cat([rot6d, rot_vel, positions, lin_vel], dim=-1)  # (..., T, K, 18)
    return per_tracker.flatten(-2)


def tracker_features_np(
    global_rot: np.ndarray, positions: np.ndarray, fps: float = 30.0
) -> np.ndarray:
    """Numpy front end of `tracker_features` (float64 in and out)."""
    with torch.no_grad():
        out = tracker_features(
            torch.from_numpy(np.asarray(global_rot, dtype=np.float64)),
            torch.from_numpy(np.asarray(positions, dtype=np.float64)),
            fps,
        )
    return out.numpy()


def trackers_from_fk(global_rot: Tensor, joints: Tensor) -> tuple[Tensor, Tensor]:
    """Head and wrist poses from FK output: (..., T, 22, 3, 3), (..., T, 22, 3) →
    (..., T, 3, 3, 3), (..., T, 3, 3) in the order of `TRACKER_JOINTS`."""
    idx = list(TRACKER_JOINTS)
    return global_rot[..., idx, :, :], joints[..., idx, :]


# --- window normalisation ------------------------------------------------------------------------


@dataclass(frozen=True)
class WindowFrame:
    """Where a window's model frame sits in the world.

    origin: (..., 3), the head's first-frame position with y = the floor height (0 by default).
    World from model: p_world = p_model + origin; rotations are unchanged.
    """

    origin: Tensor


def normalize_window(
    rot: Tensor,
    pos: Tensor,
    *,
    head_index: int = 0,
    floor: float = 0.0,
) -> tuple[Tensor, Tensor, WindowFrame]:
    """Tracker poses (..., T, K, 3, 3), (..., T, K, 3) in world → in the window's model frame.

    The head is tracker `head_index` (0 in `TRACKER_JOINTS` order). Positions lose the head's
    first-frame (x, z) and the floor height (world y); rotations are returned as given.
    """
    if pos.dim() < 3 or rot.shape[:-2] != pos.shape[:-1]:
        raise ValueError(
            f"expected rot (..., T, K, 3, 3) and pos (..., T, K, 3); "
            f"got {tuple(rot.shape)} and {tuple(pos.shape)}"
        )
    head0 = pos[..., 0, head_index, :]
    height = torch.full_like(head0[..., 1], float(floor))
    origin = torch.stack([head0[..., 0], height, head0[..., 2]], dim=-1)
    return rot, pos - origin[..., None, None, :], WindowFrame(origin=origin)


def _lift(t: Tensor, batch_dims: int, total_dims: int, tail: int) -> Tensor:
    """Insert singleton dims after the first `batch_dims` dims so `t` broadcasts to total_dims."""
    extra = total_dims - batch_dims - tail
    if extra < 0:
        raise ValueError(
            f"values with {total_dims} dims cannot hold the window frame's {batch_dims} batch dims"
        )
    return t.reshape(*t.shape[:batch_dims], *([1] * extra), *t.shape[batch_dims:])


def normalize_positions(pos: Tensor, frame: WindowFrame) -> Tensor:
    """World positions (..., *, 3) (scene points, joints) → the window's model frame."""
    batch = frame.origin.dim() - 1
    return pos - _lift(frame.origin, batch, pos.dim(), 1).to(pos)


def denormalize_positions(pos: Tensor, frame: WindowFrame) -> Tensor:
    """Positions (..., *, 3) in the model frame (joints, root translation) → world."""
    batch = frame.origin.dim() - 1
    return pos + _lift(frame.origin, batch, pos.dim(), 1).to(pos)


# --- windows -------------------------------------------------------------------------------------


def window_starts(
    num_frames: int, n: int = WINDOW, stride: int = DEFAULT_STRIDE, *, cover_tail: bool = True
) -> list[int]:
    """First frames of the length-`n` windows of a clip, `stride` apart.

    A clip shorter than `n` has no full window: the result is empty (the streaming sampler pads
    its cold start instead). With `cover_tail`, when the regular starts leave frames uncovered at
    the end, one more window is aligned to the clip's last frame (it overlaps its predecessor
    by more than n − stride), so every frame lies in some window.
    """
    if n <= 0 or stride <= 0:
        raise ValueError(f"window length and stride must be positive; got n={n}, stride={stride}")
    if num_frames < n:
        return []
    starts = list(range(0, num_frames - n + 1, stride))
    if cover_tail and starts[-1] + n < num_frames:
        starts.append(num_frames - n)
    return starts


def sliding_windows(
    array: np.ndarray, n: int = WINDOW, stride: int = DEFAULT_STRIDE, *, cover_tail: bool = True
) -> np.ndarray:
    """Windows (W, n, ...) along axis 0 at `window_starts(len(array), n, stride)`.

    A read-only view of `array` (no copy) when the starts are regular; an end-aligned tail
    window (see `window_starts`) makes it a copy. An array shorter than `n` gives W = 0.
    """
    array = np.asarray(array)
    starts = window_starts(len(array), n, stride, cover_tail=cover_tail)
    if not starts:
        return np.empty((0, n, *array.shape[1:]), dtype=array.dtype)
    # sliding_window_view puts the window axis last; move it back to position 1 (still a view).
    view = np.moveaxis(np.lib.stride_tricks.sliding_window_view(array, n, axis=0), -1, 1)
    regular = view[::stride]
    if len(regular) == len(starts):
        return regular
    return np.concatenate([regular, view[starts[-1] : starts[-1] + 1]], axis=0)
