"""The streaming sampler's output is pinned: golden frames recorded with the sampler as it was
before the latency work (commit 8578d1d). Joint positions and root translations must agree to
1e-5 m. Published rotations (rot6d) get 1e-4: without guidance the networks now compute only the
frames that are not kept (`model.layers.encode_tail`), which changes float rounding (the networks'
outputs agree to 1e-5: tested below), and with random weights some 6D outputs are nearly
degenerate, so Gram-Schmidt amplifies that rounding (seen: 3e-5 in 0.02 % of the numbers).
Re-recorded twice since, for intended changes of results: when the sampler began to mark
cold-start padding invalid to the denoiser (with the mark forced off, the new code met the old
recording), and when each window's noise began to come from its own seed (`window_seed`, so any
model backend draws the same noise for a window) instead of one generator per sampler (with that
generator put back, the new code met the old recording exactly), and when each scene crop's
picks began to come from its own seed (`crop_seed`, so a crop is a function of its recipe and a
backend holding the scene cuts the same points) instead of one generator per sampler (again,
with that generator put back, the new code met the old recording exactly). When the heading
normalisation (an experiment) was removed, the two cases that used it were re-recorded without
it by the code of the time; the other two cases' recordings came out unchanged.

Random weights (seed 0) are enough: every published number passes through the whole path (window,
normalisation, scene crop and cache, prior, denoiser, inpainting, guidance, FK), so an
optimisation that changes any of it shows. Cases: the tiny config with guidance on at stride 1,
and at its own stride; the realtime config at stride 1, K=1 without guidance (the service's
latency mode) and K=2 with guidance.

Regenerate (only when a change of results is intended) with
`.venv/bin/python -m tests.model.test_sampler_golden`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from model.config import SamplerConfig, get_config
from model.s2fusion import S2Fusion
from model.sampler import StreamingSampler, run_offline
from model.scene import Scene
from model.scene_crop import CropSpec, crop_seed, crop_world
from model.signals import WindowFrame

GOLDEN = Path(__file__).parent / "golden" / "sampler_windows.npz"
TOL = {"rot6d": 1e-4, "root": 1e-5, "joints": 1e-5}

# name: (config, frames, sampler options)
CASES: dict[str, tuple[str, int, dict[str, Any]]] = {
    "tiny_stride1_guided": ("tiny", 60, {"stride": 1, "steps": 2, "guidance": True}),
    "tiny_own_stride": ("tiny", 70, {"guidance": False}),
    "realtime_stride1_k1": ("realtime", 150, {"stride": 1, "steps": 1, "guidance": False}),
    "realtime_stride1_k2_guided": ("realtime", 24, {"stride": 1, "steps": 2, "guidance": True}),
}


def _walking(t: int) -> tuple[np.ndarray, np.ndarray]:
    """Head and hands walking at 1.2 m/s (the scene cache re-encodes) and turning slowly."""
    base = np.array([[0.0, 1.6, 0.0], [0.3, 1.0, 0.1], [-0.3, 1.0, 0.1]], np.float32)
    pos = np.tile(base, (t, 1, 1))
    pos[:, :, 2] += (1.2 * np.arange(t) / 30.0)[:, None]
    pos[:, :, 1] += (0.02 * np.sin(np.arange(t) / 3.0))[:, None]
    yaw = 0.03 * np.arange(t)
    quat = np.zeros((t, 3, 4), np.float32)
    quat[..., 1] = np.sin(yaw / 2)[:, None]
    quat[..., 3] = np.cos(yaw / 2)[:, None]
    return pos.astype(np.float32), quat


def _scene() -> Scene:
    rng = np.random.default_rng(0)
    n = 6000
    floor = np.column_stack([rng.uniform(-3, 3, n), np.zeros(n), rng.uniform(-3, 6, n)])
    box = rng.uniform([0.2, 0.0, 0.5], [0.8, 0.5, 1.5], (800, 3))  # furniture beside the path
    return Scene(points=np.concatenate([floor, box]).astype(np.float32), floor_height=0.0)


def _model(name: str) -> S2Fusion:
    run = get_config(name)
    sampling = run.sampler
    if name == "realtime":  # recorded before realtime's sampling changed (a model change)
        sampling = SamplerConfig(steps=2, t_start=200, noise_init=True, temperature=1.0)
    # Recorded before the hand alignment (a change of the published pose, tested on its own).
    return S2Fusion(run.model, dataclasses.replace(sampling, align_hands=False)).eval()


def run_case(name: str) -> dict[str, np.ndarray]:
    cfg_name, frames, options = CASES[name]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = _model(cfg_name)
        pos, quat = _walking(frames)
        out = run_offline(model, pos, quat, _scene(), seed=3, **options)
    finally:
        torch.set_num_threads(threads)
    return {"rot6d": out.rot6d, "root": out.root, "joints": out.joints}


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    with np.load(GOLDEN) as data:
        return dict(data)


@pytest.mark.parametrize("name", list(CASES))
def test_sampler_output_equals_the_recorded_one(name: str, golden: dict[str, np.ndarray]) -> None:
    got = run_case(name)
    for key, value in got.items():
        want = golden[f"{name}/{key}"]
        assert value.shape == want.shape, key
        np.testing.assert_allclose(value, want, rtol=0, atol=TOL[key], err_msg=f"{name}/{key}")


@pytest.mark.parametrize("cfg_name", ["tiny", "realtime"])
def test_networks_computing_the_tail_only_give_the_full_outputs(cfg_name: str) -> None:
    torch.manual_seed(0)
    model = _model(cfg_name)
    n = model.cfg.window
    cond_dim = model.denoiser.frame_in.in_features - 132
    x, cond = torch.randn(2, n, 132), torch.randn(2, n, cond_dim)
    t = torch.tensor([40, 7])
    scene = torch.randn(2, model.cfg.scene.out_dim)
    z = torch.randn(2, model.prior.latent_dim)
    with torch.inference_mode():
        full_x0 = model.denoiser(x, t, cond, scene)
        full_prior = model.prior.decode(z, cond)
        for start in (1, n // 2, n - 1):
            x0 = model.denoiser(x, t, cond, scene, start=start)
            prior = model.prior.decode(z, cond, start)
            for got, full in ((x0, full_x0), (prior, full_prior)):
                assert got.shape == full.shape and not got[:, :start].any()
                torch.testing.assert_close(got[:, start:], full[:, start:], rtol=0, atol=1e-5)


def _write() -> None:
    arrays = {f"{n}/{k}": v for n in CASES for k, v in run_case(n).items()}
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **arrays)
    print(f"wrote {GOLDEN}: {len(arrays)} arrays")


if __name__ == "__main__":
    _write()


def test_the_crop_from_the_kept_subset_is_the_crop_of_the_whole_scene() -> None:
    torch.manual_seed(0)
    model = _model("tiny")
    scene = _scene()
    sampler = StreamingSampler(model, scene, seed=5)
    cfg = model.cfg.scene
    frame = WindowFrame(torch.zeros(3))
    pos, _ = _walking(400)  # walks 16 m: off the 9 m floor at the end (the nearest-points case)
    for i, end in enumerate(range(model.cfg.window, 400, 23)):
        heads = pos[end - model.cfg.window : end, 0]
        origin = np.array([heads[0, 0], 0.0, heads[0, 2]], np.float32)
        spec = CropSpec(scene.content_hash(), heads, origin, crop_seed(5, i), 1.0, 0.0, frame)
        want = crop_world(spec, scene.points, cfg)
        assert np.array_equal(crop_world(spec, sampler._subset_for(spec), cfg), want)
    assert sampler._subset is not None and len(sampler._subset.points) < len(scene.points)
