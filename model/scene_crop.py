"""A window's scene crop as a recipe (`CropSpec`): which scene (by content hash), around which
heads, from which seed, at which body size, and the window frame it is encoded in.

The crop is a pure function of its recipe and the scene's points (`crop_world`), so the process
that holds the scene can cut it: the streaming sampler does so itself, and a model backend that
keeps scenes apart from the service (Ray Serve replicas) cuts the same points from the recipe
alone — a window request then never carries a point cloud. `key` names a crop by its content
(equal keys: equal crops), so encoded crops can be cached and shared across sessions, processes
and machines.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from model.body_scale import to_model_space
from model.config import SceneConfig
from model.scene import crop_scene
from model.signals import WindowFrame


@dataclass(frozen=True, eq=False)  # identity: it holds arrays
class CropSpec:
    """scene: the scene's content hash (`Scene.content_hash`); heads (T, 3) and origin (3,):
    world positions at the user's real size (the crop's boxes go around the real heads); seed:
    the crop's random picks; scale, ground: the user's size S and the floor S scales about;
    frame: the window frame the crop is encoded in (model size)."""

    scene: str
    heads: np.ndarray
    origin: np.ndarray
    seed: int
    scale: float
    ground: float
    frame: WindowFrame

    @property
    def key(self) -> str:
        """The crop's name, from everything that decides its points."""
        h = hashlib.blake2b(self.scene.encode(), digest_size=16)
        for part in (self.heads, self.origin, self.frame.origin.numpy()):
            h.update(np.ascontiguousarray(part, np.float32).tobytes())
        h.update(np.int64(self.seed).tobytes())
        h.update(np.array([self.scale, self.ground], np.float64).tobytes())
        return h.hexdigest()


def crop_seed(session_seed: int, crop_index: int) -> int:
    """The seed of a session's crop_index-th crop (its picks depend on nothing else)."""
    seq = np.random.SeedSequence([session_seed & (2**63 - 1), crop_index, 0x5CE7E])
    return int(seq.generate_state(1, np.uint64)[0] & np.uint64(2**63 - 1))


def crop_world(spec: CropSpec, points: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """The crop's points (P, 3), world frame at the model's body size. `points`: the scene's
    points, or any subset of them (in scene order) that holds every point within the crop's
    boxes, when one lies there (`StreamingSampler` keeps such a subset): the same crop."""
    rng = np.random.default_rng(spec.seed)
    origin = np.asarray(spec.origin, np.float32)
    world = crop_scene(
        points, spec.heads, cfg.n_points, rng, origin=origin,
        half_width=cfg.half_width, below=cfg.below, above=cfg.above,
    ) + origin  # fmt: skip
    return to_model_space(world, spec.scale, spec.ground)


def points_to_window(world: Tensor, frame: WindowFrame) -> Tensor:
    """World points (..., P, 3) → the window frame."""
    return world - frame.origin.to(world)


def encoded_points(spec: CropSpec, world: np.ndarray) -> Tensor:
    """(1, P, 3) float32: the crop as its scene encoder sees it (in the frame it is encoded in)."""
    return points_to_window(torch.from_numpy(world), spec.frame)[None].float()
