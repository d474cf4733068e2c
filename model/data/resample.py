"""Resampling motion to another frame rate: slerp for rotations, lerp for translations.

Works for any pair of rates (120 -> 30, 100 -> 30, 24 -> 30). Output frame k sits at time
k / target_fps; frames run while that time is inside the source clip, so the first frame is kept
and no frame is extrapolated. When the rates divide exactly (120 -> 30) every output frame is a
copy of a source frame.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from model import rotations_np as rot
from model.data.clip import SmplClip
from model.data.mocap import MocapClip

_SNAP = 1e-9  # fractional positions closer than this to a source frame snap onto it


def sample_positions(
    num_frames: int, fps: float, target_fps: float
) -> tuple[np.ndarray, np.ndarray]:
    """(index of the frame before, fraction towards the next) for each output frame."""
    if fps <= 0 or target_fps <= 0:
        raise ValueError(f"frame rates must be positive, got {fps} -> {target_fps}")
    if num_frames < 1:
        raise ValueError("cannot resample an empty clip")
    # Count output frames with exact rational arithmetic where possible: (T-1)*target/fps.
    count = int(np.floor((num_frames - 1) * target_fps / fps + _SNAP)) + 1
    pos = np.arange(count, dtype=np.float64) * (fps / target_fps)
    base = np.floor(pos + _SNAP).astype(np.int64)
    frac = pos - base
    frac[np.abs(frac) < _SNAP] = 0.0
    base = np.minimum(base, num_frames - 1)
    return base, np.clip(frac, 0.0, 1.0)


def resample_linear(x: np.ndarray, fps: float, target_fps: float) -> np.ndarray:
    """Lerp along axis 0 (positions, translations)."""
    base, frac = sample_positions(x.shape[0], fps, target_fps)
    nxt = np.minimum(base + 1, x.shape[0] - 1)
    w = frac.reshape(-1, *([1] * (x.ndim - 1)))
    return (1.0 - w) * x[base] + w * x[nxt]


def resample_quat(q: np.ndarray, fps: float, target_fps: float) -> np.ndarray:
    """Shortest-arc slerp along axis 0 of (T, ..., 4) quaternions (x, y, z, w)."""
    base, frac = sample_positions(q.shape[0], fps, target_fps)
    nxt = np.minimum(base + 1, q.shape[0] - 1)
    t = frac.reshape(-1, *([1] * (q.ndim - 1)))
    out = rot.quat_slerp(q[base], q[nxt], np.broadcast_to(t, (*q[base].shape[:-1], 1)).copy())
    exact = frac == 0.0
    out[exact] = q[base[exact]]  # keep source frames bit for bit where no blending is needed
    return out


def resample_clip(clip: SmplClip, target_fps: float) -> SmplClip:
    """The clip at `target_fps` (unchanged when the rates already match)."""
    if abs(clip.fps - target_fps) < 1e-9:
        return clip
    return replace(
        clip,
        local_quat=resample_quat(clip.local_quat, clip.fps, target_fps),
        root_translation=resample_linear(clip.root_translation, clip.fps, target_fps),
        fps=float(target_fps),
        meta={**clip.meta, "source_fps": f"{clip.fps:g}"},
    )


def resample_mocap(clip: MocapClip, target_fps: float) -> MocapClip:
    """A source clip at `target_fps`: world positions lerped, world rotations slerped per joint.

    Retargeting runs after this, so every output frame's bones match the (interpolated) source's
    exactly, and a 120 Hz file costs a quarter of the work.
    """
    if abs(clip.fps - target_fps) < 1e-9:
        return clip
    quat = rot.matrix_to_quat(clip.global_rotations)
    return replace(
        clip,
        global_positions=resample_linear(clip.global_positions, clip.fps, target_fps),
        global_rotations=rot.quat_to_matrix(resample_quat(quat, clip.fps, target_fps)),
        fps=float(target_fps),
        meta={**clip.meta, "source_fps": f"{clip.fps:g}"},
    )
