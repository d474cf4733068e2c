"""The whole model: each part's loss, its parameters, sampling under every ablation switch."""

from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

from model.s2fusion import PARTS, S2Fusion
from tests.model.model_helpers import one_thread, random_batch, tiny_config  # noqa: F401


def test_each_part_trains_only_its_own_weights() -> None:
    torch.manual_seed(0)
    model = S2Fusion(tiny_config())
    batch = random_batch(model.cfg)
    owned = [set(map(id, model.part_parameters(p))) for p in PARTS]
    assert all(not (a & b) for a, b in itertools.combinations(owned, 2))
    for part, params in zip(PARTS, owned, strict=True):
        model.zero_grad()
        loss, logs = model.loss(part, batch)
        assert torch.isfinite(loss) and logs
        loss.backward()
        touched = {id(p) for p in model.parameters() if p.grad is not None}
        assert touched and touched <= params, part
    with pytest.raises(ValueError, match="unknown part"):
        model.loss("scene", batch)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "use_prior,use_scene,use_pae", list(itertools.product([True, False], repeat=3))
)
def test_sample_under_every_ablation(use_prior: bool, use_scene: bool, use_pae: bool) -> None:
    torch.manual_seed(0)
    cfg = tiny_config(use_prior=use_prior, use_scene=use_scene, use_pae=use_pae)
    cfg = dataclasses.replace(
        cfg, guidance=dataclasses.replace(cfg.guidance, penetration=True, phase=True)
    )
    model = S2Fusion(cfg).eval()
    batch = random_batch(cfg, b=2)
    out = model.sample(batch.features, batch.scene_points, generator=torch.Generator())
    assert out.shape == (2, cfg.window, 132) and torch.isfinite(out).all()
    if use_scene:
        with pytest.raises(ValueError, match="scene_points"):
            model.sample(batch.features, None)


def test_sampling_with_fusion_and_no_init_noise_keeps_a_prior_the_denoiser_ignores() -> None:
    """A denoiser that ignores x_t (a constant) still returns a blend that leans on the prior's
    sample when it is not noised first and the fusion is on; without them, only the constant."""
    torch.manual_seed(0)
    cfg = tiny_config()
    model = S2Fusion(cfg).eval()
    model.cfg.diffusion.t_start = 4  # of the tiny config's 100: little noise
    batch = random_batch(cfg, b=2)
    model.denoiser.forward = lambda x_t, *a, **k: torch.zeros_like(x_t)  # type: ignore[method-assign]
    gen = torch.Generator

    def run(noise_init: bool, fusion: float) -> torch.Tensor:
        model.cfg.diffusion.noise_init, model.cfg.diffusion.fusion_sigma = noise_init, fusion
        return model.sample(
            batch.features, batch.scene_points, generator=gen().manual_seed(1), steps=1
        )

    with torch.no_grad():
        cond, _ = model.condition(batch.features)
        prior = model.prior.sample(cond, gen().manual_seed(1))
    plain, fused = run(True, 0.0), run(False, 0.09)
    assert not plain.any()  # x̂₀ = G = 0
    c = model.diffusion.fuse(prior, torch.full((2,), 4), torch.zeros_like(prior), 0.09)
    torch.testing.assert_close(fused, c)
    assert float(fused.abs().mean()) > 0.1 * float(prior.abs().mean())


def test_prior_input_rows_are_the_samplers_first_input() -> None:
    """With train.prior_input 1, every denoiser row gets what sampling feeds it: the prior's
    sample (eval mode, whatever the prior's mode) at t_start; the prior gets no gradient."""
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg.diffusion.noise_init, cfg.prior.temperature = False, 0.0  # the realtime sampling
    model = S2Fusion(cfg).train()
    batch = random_batch(cfg, b=3)
    cond, _ = model.condition(batch.features)
    t = torch.zeros(3, dtype=torch.long)
    noisy = torch.randn(3, cfg.window, 132)
    t2, x2 = model._prior_rows(t, noisy, cond, torch.ones(3, dtype=torch.bool))
    assert (t2 == cfg.diffusion.t_start).all() and not (t == t2).all()  # inputs not mutated
    assert model.prior.training  # its mode is restored
    with torch.no_grad():
        expected = model.prior.eval().sample(cond, None, 0, cfg.prior.temperature)
    torch.testing.assert_close(x2, expected)
    t3, x3 = model._prior_rows(t, noisy, cond, torch.tensor([True, False, True]))
    assert t3.tolist() == [cfg.diffusion.t_start, 0, cfg.diffusion.t_start]
    assert torch.equal(x3[1], noisy[1])

    model.train().cfg.train.prior_input = 1.0
    model.zero_grad()
    loss, _ = model.loss("denoiser", batch)
    loss.backward()
    assert all(p.grad is None for p in model.prior.parameters())
    assert any(p.grad is not None for p in model.denoiser.parameters())


@pytest.mark.parametrize("key", ["prior_input", "cold_start"])
def test_training_fractions_are_checked(key: str) -> None:
    cfg = tiny_config()
    setattr(cfg.train, key, 1.5)
    with pytest.raises(ValueError, match=key):
        cfg.validate()


def test_standardised_diffusion_runs_in_the_standardised_space() -> None:
    """With diffusion.standardize, the denoiser sees and predicts (m − μ)/σ, and what comes
    out (samples, loss targets) is back in rot6d; without it there are no such buffers."""
    torch.manual_seed(0)
    assert "motion_mean" not in S2Fusion(tiny_config()).state_dict()  # old checkpoints load
    with pytest.raises(ValueError, match="standardize"):
        S2Fusion(tiny_config()).set_motion_stats(torch.zeros(132), torch.ones(132))
    cfg = tiny_config()
    cfg.diffusion.standardize, cfg.diffusion.noise_init = True, False
    cfg.diffusion.fusion_sigma = 0.0
    model = S2Fusion(cfg).eval()
    mean, std = torch.randn(132) * 0.3, torch.rand(132) * 0.2 + 0.05
    model.set_motion_stats(mean, std)
    assert {"motion_mean", "motion_std"} <= set(model.state_dict())
    batch = random_batch(cfg, b=2)
    seen: list[torch.Tensor] = []

    def identity(x_t: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        seen.append(x_t.detach().clone())
        return x_t

    model.denoiser.forward = identity  # type: ignore[method-assign]
    with torch.no_grad():
        out = model.sample(
            batch.features,
            batch.scene_points,
            generator=torch.Generator().manual_seed(1),
            steps=1,
            guidance=False,
        )
        cond, _ = model.condition(batch.features)
        prior = model.prior.sample(cond, torch.Generator().manual_seed(1), 0, cfg.prior.temperature)
    torch.testing.assert_close(seen[0], (prior - mean) / std)  # x at t_start, standardised
    torch.testing.assert_close(out, prior, rtol=0, atol=1e-5)  # and back
    model.diffusion.sample_t = lambda b, *a, **k: torch.zeros(b, dtype=torch.long)  # type: ignore[method-assign]
    seen.clear()
    loss, _ = model.loss("denoiser", batch)
    target = (batch.motion - mean) / std
    torch.testing.assert_close(seen[0], target, rtol=0, atol=0.1)  # t = 0: nearly x₀
    assert float(loss) < 1e-2  # the identity at t = 0 is nearly right in rot6d
