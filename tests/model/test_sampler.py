"""Streaming sampler: kept frames, window seams, seeds, cold start, scene cache, world placement.

The seam test needs a model that has learned something: a tiny denoiser is trained (a few
seconds) on legs swinging with a random phase under static trackers, so only the frames already
published can tell the phase to the next window.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model.baseline import Baseline
from model.batch import Batch
from model.metrics import seam_jump_mm
from model.rotations import matrix_to_rot6d, rot6d_to_matrix
from model.s2fusion import S2Fusion
from model.sampler import StreamingSampler, run_offline
from model.scene import Scene
from model.signals import denormalize_rotations
from model.skeleton import HEAD
from tests.model.model_helpers import (  # noqa: F401
    STATIC_POS,
    STATIC_QUAT,
    one_thread,
    static_features,
    swinging_legs,
    tiny_config,
)


@pytest.fixture(scope="module")
def trained() -> S2Fusion:
    torch.manual_seed(0)
    cfg = tiny_config(use_prior=False, use_pae=False, use_scene=False)
    cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, steps=5))
    model = S2Fusion(cfg)
    n, b = cfg.window, 32
    feats = static_features(n).expand(b, -1, -1)
    opt = torch.optim.AdamW(model.part_parameters("denoiser"), 2e-3)
    for _ in range(300):
        motion = swinging_legs(torch.rand(b) * 2 * math.pi, n)
        zeros = torch.zeros(b, n, 22, 3)
        batch = Batch(feats, motion, zeros, zeros[..., 0, :], None, torch.ones(b, n, dtype=bool))
        loss, _ = model.loss("denoiser", batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def _rot6d(local_rot: np.ndarray) -> np.ndarray:
    return matrix_to_rot6d(torch.from_numpy(local_rot)).reshape(-1).numpy()


def _static(t: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(STATIC_POS, (t, 1, 1)), np.tile(STATIC_QUAT, (t, 1, 1))


def _walking(t: int) -> tuple[np.ndarray, np.ndarray]:
    """Trackers moving forward at 1 m/s and turning slowly (to exercise yaw removal)."""
    pos, _ = _static(t)
    pos = pos.copy()
    pos[:, :, 2] += (np.arange(t) / 30.0)[:, None]
    yaw = 0.02 * np.arange(t)
    quat = np.zeros((t, 3, 4), np.float32)
    quat[..., 1] = np.sin(yaw / 2)[:, None]
    quat[..., 3] = np.cos(yaw / 2)[:, None]
    return pos, quat


def test_window_seams_jump_less_with_inpainting(trained: S2Fusion) -> None:
    pos, quat = _static(64)
    kept = run_offline(trained, pos, quat, seed=0, inpaint=True)
    free = run_offline(trained, pos, quat, seed=0, inpaint=False)
    assert kept.seams == free.seams == list(range(4, 64, 4))
    jump_kept = seam_jump_mm(kept.joints, kept.seams)
    jump_free = seam_jump_mm(free.joints, free.seams)
    assert jump_kept < jump_free


@pytest.mark.parametrize("remove_yaw", [False, True])
def test_kept_frames_equal_the_published_ones(trained: S2Fusion, remove_yaw: bool) -> None:
    model = S2Fusion(dataclasses.replace(trained.cfg, remove_yaw=remove_yaw))
    model.load_state_dict(trained.state_dict())
    sampler = StreamingSampler(model, seed=3)
    pos, quat = _walking(40)
    published: list[np.ndarray] = []  # world rot6d per frame
    checked = 0
    for t in range(40):
        out = sampler.push(pos[t], quat[t])
        if not out:
            continue
        run = sampler.last_run
        assert run is not None
        kept = run.known_mask.nonzero().flatten()
        if len(kept):
            local = run.motion[kept].reshape(-1, 22, 6)
            mats = rot6d_to_matrix(local.double())
            mats[:, 0] = denormalize_rotations(mats[:, 0], run.frame).to(mats)
            world = matrix_to_rot6d(mats).reshape(len(kept), -1).float().numpy()
            expected = np.stack(published[-len(kept) :])
            np.testing.assert_allclose(world, expected, atol=1e-5)
            # the kept frames are the ones just before the newest stride
            assert int(kept[-1]) == model.cfg.window - len(out) - 1
            checked += 1
        published += [_rot6d(f.local_rot) for f in out]
    assert checked >= 5


def test_fixed_seed_identical_output(trained: S2Fusion) -> None:
    pos, quat = _walking(24)
    a = run_offline(trained, pos, quat, seed=7)
    b = run_offline(trained, pos, quat, seed=7)
    c = run_offline(trained, pos, quat, seed=8)
    np.testing.assert_array_equal(a.joints, b.joints)
    assert not np.array_equal(a.joints, c.joints)


def test_cold_start_indices_times_flush_and_world_placement(trained: S2Fusion) -> None:
    sampler = StreamingSampler(trained, seed=0)
    pos, quat = _walking(10)
    frames = []
    counts = []
    for t in range(10):
        out = sampler.push(pos[t], quat[t], t_capture_ns=1000 + t)
        counts.append(len(out))
        frames += out
    assert counts == [0, 0, 0, 4, 0, 0, 0, 4, 0, 0]  # stride 4, first run on the 4th frame
    frames += sampler.flush()
    assert sampler.flush() == []
    assert [f.index for f in frames] == list(range(10))
    assert [f.t_capture_ns for f in frames] == [1000 + t for t in range(10)]
    for f, p in zip(frames, pos, strict=True):
        np.testing.assert_allclose(f.joints[HEAD], p[0], atol=1e-5)  # the head on its tracker
        np.testing.assert_allclose(f.joints[0], f.root_translation, atol=1e-6)
        eye = f.local_rot @ np.swapaxes(f.local_rot, -1, -2)
        np.testing.assert_allclose(eye, np.tile(np.eye(3), (22, 1, 1)), atol=1e-5)
    with pytest.raises(ValueError, match="positions"):
        sampler.push(np.zeros((2, 3)), quat[0])
    with pytest.raises(ValueError, match="NaN"):
        sampler.push(np.full((3, 3), np.nan), quat[0])


def test_scene_feature_cached_while_the_body_stays() -> None:
    torch.manual_seed(0)
    model = S2Fusion(tiny_config())
    rng = np.random.default_rng(0)
    floor = np.column_stack(
        [rng.uniform(-3, 3, 4000), np.zeros(4000), rng.uniform(-3, 3, 4000)]
    ).astype(np.float32)
    scene = Scene(points=floor, floor_height=0.0)
    sampler = StreamingSampler(model, scene, seed=0)
    pos, quat = _static(16)
    for t in range(16):
        sampler.push(pos[t], quat[t])
    assert (sampler.runs, sampler.scene_encodes) == (4, 1)
    moved = pos[0].copy()
    moved[:, 0] += 1.0  # one metre to the side: the window origin leaves its cell
    for _ in range(16):
        sampler.push(moved, quat[0])
    assert sampler.runs == 8 and sampler.scene_encodes >= 2
    with pytest.raises(ValueError, match="give the sampler a Scene"):
        StreamingSampler(model, None)


def test_run_offline_accepts_the_baseline() -> None:
    torch.manual_seed(0)
    model = Baseline(tiny_config())
    pos, quat = _walking(21)
    out = run_offline(model, pos, quat)
    assert out.joints.shape == (21, 22, 3) and out.rot6d.shape == (21, 132)
    assert out.seams[-1] == 20  # the flushed tail
