"""`SessionSampler`: the streaming sampler with its window run split in two, so that the model
worker can stack the windows of several sessions into ONE forward pass.

`add` queues a frame without running; `prepare` builds one window's inputs exactly as
`StreamingSampler._run` does (normalised features, scene crop + cached feature, the kept frames),
`finish` publishes the window's newest frames from the motion the model returned. `run_batch`
stacks requests (cold-start windows get an all-false keep mask, which is what "nothing known"
means to the diffusion sampler) and calls `model.sample` once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.config import MOTION_DIM
from model.rotations import quat_to_matrix
from model.sampler import PoseFrame, StreamingSampler, WindowModel, WindowRun
from model.signals import WindowFrame, normalize_window, tracker_features


@dataclass
class WindowRequest:
    sampler: SessionSampler
    features: Tensor  # (1, N, 54)
    points: Tensor | None  # (1, P, 3) window frame
    scene_feature: Tensor | None
    known: Tensor | None  # (1, N, 132)
    known_mask: Tensor | None  # (1, N)
    frame: WindowFrame
    n_new: int
    head_world: np.ndarray  # (n_new, 3)


class SessionSampler(StreamingSampler):
    def add(self, positions: np.ndarray, quats: np.ndarray, t_capture_ns: int | None) -> None:
        """Queue one frame of tracker poses (3, 3) / (3, 4) without running the model."""
        pos = np.asarray(positions, dtype=np.float32)
        quat = np.asarray(quats, dtype=np.float32)
        if pos.shape != (3, 3) or quat.shape != (3, 4):
            raise ValueError(
                f"expected positions (3, 3), quats (3, 4), got {pos.shape} {quat.shape}"
            )
        if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
            raise ValueError("tracker poses contain NaN or inf")
        if self._first is None:
            self._first = (pos, quat)
        self._pos.append(pos)
        self._quat.append(quat)
        self._times.append(t_capture_ns)
        self.frames_in += 1

    def prepare(self) -> WindowRequest:
        if self.pending <= 0:
            raise ValueError("no pending frames to run a window on")
        n_new = min(self.pending, self.window)
        pos, quat = self._window_arrays()
        rot = quat_to_matrix(torch.from_numpy(quat))
        rot_n, pos_n, frame = normalize_window(
            rot, torch.from_numpy(pos), remove_yaw=self.model.cfg.remove_yaw
        )
        features = tracker_features(rot_n, pos_n, self.model.cfg.fps)[None].float()
        points, feature = self._scene_for(pos, frame)
        known, mask = self._known(frame) if self.inpaint else (None, None)
        head = pos[self.window - n_new :, 0]
        return WindowRequest(self, features, points, feature, known, mask, frame, n_new, head)

    def finish(self, req: WindowRequest, motion: Tensor) -> list[PoseFrame]:
        """Publish from this window's motion (N, 132)."""
        self.runs += 1
        kept = req.known_mask[0] if req.known_mask is not None else None
        if kept is None:
            kept = torch.zeros(self.window, dtype=torch.bool)
        self.last_run = WindowRun(motion, kept, req.frame)
        return self._publish(motion[self.window - req.n_new :], req.frame, req.head_world)


def batch_key(s: SessionSampler) -> tuple[int, int | None, bool]:
    """Sessions whose windows may share a forward pass: same model, steps and guidance."""
    return (id(s.model), s.steps, s.guidance)


def run_batch(requests: Sequence[WindowRequest]) -> list[list[PoseFrame]]:
    """One `model.sample` over the stacked windows of samplers sharing a `batch_key`."""
    if not requests:
        return []
    first = requests[0].sampler
    if any(batch_key(r.sampler) != batch_key(first) for r in requests):
        raise ValueError("run_batch needs samplers of one model, step count and guidance")
    model: WindowModel = first.model
    n = first.window
    features = torch.cat([r.features for r in requests])
    points = _cat_or_none([r.points for r in requests])
    feature = _cat_or_none([r.scene_feature for r in requests])
    known: Tensor | None = None
    mask: Tensor | None = None
    if any(r.known is not None for r in requests):
        known = torch.cat(
            [r.known if r.known is not None else torch.zeros(1, n, MOTION_DIM) for r in requests]
        )
        mask = torch.cat(
            [
                r.known_mask if r.known_mask is not None else torch.zeros(1, n, dtype=torch.bool)
                for r in requests
            ]
        )
    with torch.no_grad():
        motion = model.sample(
            features,
            points,
            known,
            mask,
            first.generator,
            scene_feature=feature,
            steps=first.steps,
            guidance=first.guidance,
        )
    return [r.sampler.finish(r, motion[i]) for i, r in enumerate(requests)]


def _cat_or_none(parts: list[Tensor | None]) -> Tensor | None:
    if any(p is None for p in parts):
        return None
    return torch.cat([p for p in parts if p is not None])
