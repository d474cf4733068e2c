"""Helpers for the network/sampler tests: tiny configs, static trackers, one torch thread."""

from __future__ import annotations

import dataclasses
import math
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from model.batch import Batch
from model.config import ModelConfig, RunConfig, tiny
from model.dataset import WindowDataset, build_cache
from model.rotations import axis_angle_to_matrix, matrix_to_rot6d, quat_to_matrix
from model.signals import normalize_window, tracker_features


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """Tiny networks on a shared 2-core machine run many times faster on one thread."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


CMU = Path(__file__).resolve().parents[2] / "assets" / "cmu"


def three_walk_clips(d: Path) -> Path:
    """`d` holding three copies of the bundled walk (three 'clips') and its skeleton."""
    shutil.copy(CMU / "02.asf", d / "02.asf")
    for i in (1, 2, 3):
        shutil.copy(CMU / "02_01.amc.gz", d / f"02_0{i}.amc.gz")
    return d


def two_walk_windows(factory: pytest.TempPathFactory) -> WindowDataset:
    """The tiny model's windows of two copies of the bundled walk, one of them validation: the
    training tests' data (a run saved by older code was made on exactly these)."""
    d = factory.mktemp("mocap")
    shutil.copy(CMU / "02.asf", d / "02.asf")
    for i in (1, 2):
        shutil.copy(CMU / "02_01.amc.gz", d / f"02_0{i}.amc.gz")
    cache = build_cache([d], factory.mktemp("cache"), log=lambda m: None)
    return WindowDataset(cache, tiny().model, val_fraction=0.5, seed=0, stride=4)


MODEL_SWITCHES = ("use_scene", "use_pae")
SAMPLER_SWITCHES = ("use_prior", "align_hands", "align_feet", "floor_anchor")


def tiny_config(**switches: bool) -> RunConfig:
    """The tiny config with guidance off and switches: use_scene, use_pae (the model's
    ablations), use_prior, align_hands, align_feet, floor_anchor (the sampler's)."""
    unknown = set(switches) - set(MODEL_SWITCHES) - set(SAMPLER_SWITCHES)
    if unknown:
        raise TypeError(f"tiny_config: unknown switch(es) {sorted(unknown)}")
    run = tiny()
    model = dataclasses.replace(
        run.model, **{k: v for k, v in switches.items() if k in MODEL_SWITCHES}
    )
    sampler = dataclasses.replace(
        run.sampler.unguided(), **{k: v for k, v in switches.items() if k in SAMPLER_SWITCHES}
    )
    return RunConfig(model, sampler, run.train)


# Standing still: head at 1.6 m, hands in front at hip height, all facing +Z.
STATIC_POS = np.array([[0.0, 1.6, 0.0], [0.3, 1.0, 0.1], [-0.3, 1.0, 0.1]], np.float32)
STATIC_QUAT = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (3, 1))


def static_features(n: int, fps: float = 30.0) -> torch.Tensor:
    """(n, 54) signal of the static trackers, through the sampler's own construction."""
    rot = quat_to_matrix(torch.from_numpy(np.tile(STATIC_QUAT, (n, 1, 1))))
    rot_n, pos_n, _ = normalize_window(rot, torch.from_numpy(np.tile(STATIC_POS, (n, 1, 1))))
    return tracker_features(rot_n, pos_n, fps).float()


def swinging_legs(phase: torch.Tensor, n: int, fps: float = 30.0) -> torch.Tensor:
    """Motion (B, n, 132): hips and knees swinging at 1 Hz with the given phases (B,), radians.

    The static trackers say nothing about the phase: only frames already known can fix it.
    """
    t = torch.arange(n) / fps
    ang = 0.6 * torch.sin(2 * math.pi * t[None] + phase[:, None])
    aa = torch.zeros(len(phase), n, 22, 3)
    for joint, sign in ((1, 1.0), (2, -1.0), (4, 1.0), (5, -1.0)):
        aa[..., joint, 0] = sign * ang
    return matrix_to_rot6d(axis_angle_to_matrix(aa)).reshape(len(phase), n, 132)


def random_batch(cfg: ModelConfig, b: int = 2, seed: int = 0, scene: bool = True) -> Batch:
    g = torch.Generator().manual_seed(seed)
    n = cfg.window
    return Batch(
        features=torch.randn(b, n, 54, generator=g),
        motion=torch.randn(b, n, 132, generator=g),
        joints=torch.randn(b, n, 22, 3, generator=g),
        root=torch.randn(b, n, 3, generator=g),
        scene_points=torch.randn(b, cfg.scene.n_points, 3, generator=g) if scene else None,
        mask=torch.ones(b, n, dtype=torch.bool),
    )
