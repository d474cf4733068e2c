"""The streaming sampler: the service's path from tracker poses to published SMPL frames.

A ring holds the last N frames of tracker world poses (head, left, right: positions (3, 3) and
quaternions (3, 4) x, y, z, w). Every `stride` new frames it normalises the window, crops and
encodes the scene (the feature is cached while the window origin stays in one cell), runs the
window model with the frames it already published inside the window KEPT (inpainting), and
publishes the newest `stride` frames. Cold start pads the window by repeating the first frame
(masked: those frames are never kept nor published). `run_offline` drives the same code over a
whole recording. A fixed seed gives identical output.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from model.config import MOTION_DIM, S2FusionConfig
from model.rotations import matrix_to_rot6d, quat_to_matrix, rot6d_to_matrix
from model.scene import Scene, crop_scene
from model.signals import (
    WindowFrame,
    denormalize_rotations,
    normalize_window,
    tracker_features,
    yaw_matrix,
)
from model.skeleton import HEAD, NUM_JOINTS, forward_kinematics

YAW_CACHE_BIN = np.deg2rad(15.0)  # with yaw removal the crop turns too: re-encode per 15°


class WindowModel(Protocol):
    """What the sampler needs of a model (S2Fusion and the regression baseline provide it)."""

    cfg: S2FusionConfig
    offsets: Tensor

    @property
    def uses_scene(self) -> bool: ...

    def eval(self) -> WindowModel: ...

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None: ...

    def sample(
        self,
        features: Tensor,
        scene_points: Tensor | None = None,
        known: Tensor | None = None,
        known_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
        *,
        scene_feature: Tensor | None = None,
        steps: int | None = None,
        guidance: bool = True,
    ) -> Tensor: ...


@dataclass(frozen=True)
class PoseFrame:
    """One published frame, world frame. local_rot: (22, 3, 3) parent-relative, joint 0 global;
    root_translation: (3,) pelvis; joints: (22, 3); index: frame number since the stream began;
    t_capture_ns: the capture time given with that frame's trackers, if any."""

    index: int
    local_rot: np.ndarray
    root_translation: np.ndarray
    joints: np.ndarray
    t_capture_ns: int | None = None


@dataclass(frozen=True)
class WindowRun:
    """The last window the sampler ran, for inspection: motion (N, 132) in the window frame,
    the kept frames' mask (N,) and where the window frame lies in the world."""

    motion: Tensor
    known_mask: Tensor
    frame: WindowFrame


@dataclass
class _SceneCache:
    key: tuple[int, ...]
    world_points: np.ndarray  # (P, 3) the crop, world frame
    feature: Tensor | None


class StreamingSampler:
    def __init__(
        self,
        model: WindowModel,
        scene: Scene | None = None,
        *,
        seed: int = 0,
        stride: int | None = None,
        inpaint: bool = True,
        guidance: bool = True,
        steps: int | None = None,
    ) -> None:
        cfg = model.cfg
        if model.uses_scene and scene is None:
            raise ValueError("this model uses the scene (use_scene): give the sampler a Scene")
        self.model = model.eval()
        self.scene = scene
        self.window = cfg.window
        self.stride = cfg.stride if stride is None else stride
        if not 1 <= self.stride <= self.window:
            raise ValueError(f"stride must be in [1, {self.window}], got {self.stride}")
        self.inpaint, self.guidance, self.steps = inpaint, guidance, steps
        self.generator = torch.Generator().manual_seed(seed)
        self._crop_rng = np.random.default_rng(seed)
        self._pos: deque[np.ndarray] = deque(maxlen=self.window)
        self._quat: deque[np.ndarray] = deque(maxlen=self.window)
        self._times: deque[int | None] = deque(maxlen=self.window)
        self._published: deque[np.ndarray] = deque(maxlen=self.window)  # world rot6d (132,)
        self._first: tuple[np.ndarray, np.ndarray] | None = None
        self.frames_in = 0
        self.frames_out = 0
        self.runs = 0
        self.scene_encodes = 0
        self._cache: _SceneCache | None = None
        self.last_run: WindowRun | None = None

    @property
    def pending(self) -> int:
        return self.frames_in - self.frames_out

    def push(
        self, positions: np.ndarray, quats: np.ndarray, t_capture_ns: int | None = None
    ) -> list[PoseFrame]:
        """Add one frame of tracker poses; returns the frames this call published (maybe none)."""
        pos = np.asarray(positions, dtype=np.float32)
        quat = np.asarray(quats, dtype=np.float32)
        if pos.shape != (3, 3) or quat.shape != (3, 4):
            raise ValueError(
                f"expected positions (3, 3) and quats (3, 4), got {pos.shape} {quat.shape}"
            )
        if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
            raise ValueError("tracker poses contain NaN or inf")
        if self._first is None:
            self._first = (pos, quat)
        self._pos.append(pos)
        self._quat.append(quat)
        self._times.append(t_capture_ns)
        self.frames_in += 1
        return self._run() if self.pending >= self.stride else []

    def flush(self) -> list[PoseFrame]:
        """Publish the frames still pending (end of a recording)."""
        return self._run() if self.pending > 0 else []

    # --- one window ---------------------------------------------------------------------------

    def _window_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 3, 3) and quats (N, 3, 4), padded at cold start with the first frame.

        The padding is implicitly masked: it lies before every real frame, so it is never among
        the kept (published) frames nor among the newest ones that get published.
        """
        assert self._first is not None
        pad = self.window - len(self._pos)
        pos = np.stack([self._first[0]] * pad + list(self._pos))
        quat = np.stack([self._first[1]] * pad + list(self._quat))
        return pos, quat

    def _run(self) -> list[PoseFrame]:
        n_new = self.pending
        pos, quat = self._window_arrays()
        rot = quat_to_matrix(torch.from_numpy(quat))
        rot_n, pos_n, frame = normalize_window(
            rot, torch.from_numpy(pos), remove_yaw=self.model.cfg.remove_yaw
        )
        features = tracker_features(rot_n, pos_n, self.model.cfg.fps)[None].float()
        points, feature = self._scene_for(pos, frame)
        known, known_mask = self._known(frame) if self.inpaint else (None, None)
        dev = self.model.offsets.device  # the model may live on a GPU; the ring stays on the CPU
        with torch.no_grad():
            motion = self.model.sample(
                features.to(dev),
                None if points is None else points.to(dev),
                None if known is None else known.to(dev),
                None if known_mask is None else known_mask.to(dev),
                self.generator,
                scene_feature=feature,
                steps=self.steps,
                guidance=self.guidance,
            )[0].cpu()
        self.runs += 1
        kept = torch.zeros(self.window, dtype=torch.bool) if known_mask is None else known_mask[0]
        self.last_run = WindowRun(motion, kept, frame)
        new = motion[self.window - n_new :]
        return self._publish(new, frame, pos[self.window - n_new :, 0])

    def _known(self, frame: WindowFrame) -> tuple[Tensor | None, Tensor | None]:
        """Published frames inside the window, in its frame: (1, N, 132) and mask (1, N)."""
        n_known = min(len(self._published), self.window - self.pending)
        if n_known == 0:
            return None, None
        known = torch.zeros(1, self.window, MOTION_DIM)
        mask = torch.zeros(1, self.window, dtype=torch.bool)
        end = self.window - self.pending
        world = torch.from_numpy(np.stack(list(self._published)[-n_known:]))
        known[0, end - n_known : end] = _to_window(world, frame)
        mask[0, end - n_known : end] = True
        return known, mask

    def _publish(
        self, motion: Tensor, frame: WindowFrame, head_world: np.ndarray
    ) -> list[PoseFrame]:
        """Window-frame motion (n, 132) → world PoseFrames, root placed by the tracked head."""
        local = rot6d_to_matrix(motion.reshape(-1, NUM_JOINTS, 6))
        root_world = denormalize_rotations(local[:, 0], frame)
        local = torch.cat([root_world[:, None], local[:, 1:]], dim=1)
        zero = torch.zeros(len(local), 3)
        _, joints = forward_kinematics(local, zero, self.model.offsets.detach().cpu().float())
        root = torch.from_numpy(head_world).float() - joints[:, HEAD]
        joints = joints + root[:, None]
        out: list[PoseFrame] = []
        times = list(self._times)[-len(local) :]
        for i in range(len(local)):
            self._published.append(matrix_to_rot6d(local[i]).reshape(-1).numpy())
            out.append(
                PoseFrame(
                    index=self.frames_out,
                    local_rot=local[i].numpy(),
                    root_translation=root[i].numpy(),
                    joints=joints[i].numpy(),
                    t_capture_ns=times[i],
                )
            )
            self.frames_out += 1
        return out

    # --- scene ---------------------------------------------------------------------------------

    def _scene_for(
        self, pos: np.ndarray, frame: WindowFrame
    ) -> tuple[Tensor | None, Tensor | None]:
        """Cropped points in the window frame (1, P, 3) and the (cached) scene feature."""
        if self.scene is None:
            return None, None
        cfg = self.model.cfg.scene
        origin = frame.origin.numpy()
        key = tuple(np.floor(origin[[0, 2]] / cfg.cache_region).astype(int).tolist())
        if frame.yaw is not None:
            key += (int(np.floor(float(frame.yaw) / YAW_CACHE_BIN)),)
        cache = self._cache
        if cache is None or cache.key != key:
            crop = crop_scene(
                self.scene.points, pos[:, 0], cfg.n_points, self._crop_rng, origin=origin,
                half_width=cfg.half_width, below=cfg.below, above=cfg.above,
            )  # fmt: skip
            points = _points_to_window(torch.from_numpy(crop + origin), frame)[None]
            with torch.no_grad():
                feature = self.model.encode_scene(points.to(self.model.offsets.device))
            self.scene_encodes += 1
            cache = self._cache = _SceneCache(key, crop + origin, feature)
        points = _points_to_window(torch.from_numpy(cache.world_points), frame)[None]
        return points.float(), cache.feature


def _points_to_window(world: Tensor, frame: WindowFrame) -> Tensor:
    p = world - frame.origin.to(world)
    if frame.yaw is not None:
        p = p @ yaw_matrix(frame.yaw).to(world)  # row vectors: p R = (R^T p^T)^T
    return p


def _to_window(world_motion: Tensor, frame: WindowFrame) -> Tensor:
    """World rot6d motion (n, 132) → window frame (only joint 0 is global)."""
    if frame.yaw is None:
        return world_motion.float()
    m = rot6d_to_matrix(world_motion.reshape(-1, NUM_JOINTS, 6).double())
    root = yaw_matrix(-frame.yaw.double()) @ m[:, 0]
    m = torch.cat([root[:, None], m[:, 1:]], dim=1)
    return matrix_to_rot6d(m).reshape(-1, MOTION_DIM).float()


@dataclass
class OfflineResult:
    """A whole sequence: local_rot (T, 22, 3, 3), root (T, 3), joints (T, 22, 3), rot6d (T, 132),
    and seams: the first frame of every published chunk after the first."""

    local_rot: np.ndarray
    root: np.ndarray
    joints: np.ndarray
    rot6d: np.ndarray
    seams: list[int]


def run_offline(
    model: WindowModel,
    tracker_pos: np.ndarray,
    tracker_quat: np.ndarray,
    scene: Scene | None = None,
    *,
    seed: int = 0,
    stride: int | None = None,
    inpaint: bool = True,
    guidance: bool = True,
    steps: int | None = None,
) -> OfflineResult:
    """Run the streaming sampler over tracker poses (T, 3, 3), (T, 3, 4) and collect every frame."""
    pos = np.asarray(tracker_pos)
    quat = np.asarray(tracker_quat)
    if pos.ndim != 3 or pos.shape[1:] != (3, 3) or quat.shape != (len(pos), 3, 4):
        raise ValueError(f"expected (T, 3, 3) and (T, 3, 4), got {pos.shape} and {quat.shape}")
    sampler = StreamingSampler(
        model, scene, seed=seed, stride=stride, inpaint=inpaint, guidance=guidance, steps=steps
    )
    frames: list[PoseFrame] = []
    seams: list[int] = []
    for t in range(len(pos)):
        chunk = sampler.push(pos[t], quat[t])
        if chunk and frames:
            seams.append(chunk[0].index)
        frames += chunk
    tail = sampler.flush()
    if tail and frames:
        seams.append(tail[0].index)
    frames += tail
    local = np.stack([f.local_rot for f in frames])
    return OfflineResult(
        local_rot=local,
        root=np.stack([f.root_translation for f in frames]),
        joints=np.stack([f.joints for f in frames]),
        rot6d=matrix_to_rot6d(torch.from_numpy(local)).reshape(len(frames), -1).numpy(),
        seams=seams,
    )


__all__ = ["OfflineResult", "PoseFrame", "StreamingSampler", "WindowRun", "run_offline"]
