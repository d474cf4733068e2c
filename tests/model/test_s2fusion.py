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
    run = tiny_config()
    model = S2Fusion(run.model, run.sampler)
    batch = random_batch(model.cfg)
    owned = [set(map(id, model.part_parameters(p))) for p in PARTS]
    assert all(not (a & b) for a, b in itertools.combinations(owned, 2))
    for part, params in zip(PARTS, owned, strict=True):
        model.zero_grad()
        loss, logs = model.loss(part, batch, run.train)
        assert torch.isfinite(loss) and logs
        loss.backward()
        touched = {id(p) for p in model.parameters() if p.grad is not None}
        assert touched and touched <= params, part
    with pytest.raises(ValueError, match="unknown part"):
        model.loss("scene", batch, run.train)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "use_prior,use_scene,use_pae", list(itertools.product([True, False], repeat=3))
)
def test_sample_under_every_ablation(use_prior: bool, use_scene: bool, use_pae: bool) -> None:
    torch.manual_seed(0)
    run = tiny_config(use_prior=use_prior, use_scene=use_scene, use_pae=use_pae)
    cfg, sp = run.model, run.sampler
    sp = dataclasses.replace(
        sp, guidance=dataclasses.replace(sp.guidance, penetration=True, phase=True)
    )
    model = S2Fusion(cfg, sp).eval()
    batch = random_batch(cfg, b=2)
    out = model.sample(batch.features, batch.scene_points, generator=torch.Generator())
    assert out.shape == (2, cfg.window, 132) and torch.isfinite(out).all()
    if use_scene:
        with pytest.raises(ValueError, match="scene_points"):
            model.sample(batch.features, None)


def test_prior_input_rows_are_the_samplers_first_input() -> None:
    """With train.prior_input 1, every denoiser row gets what sampling feeds it: the prior's
    sample (eval mode, whatever the prior's mode) at t_start; the prior gets no gradient."""
    torch.manual_seed(0)
    run = tiny_config()
    cfg = run.model
    sp = dataclasses.replace(run.sampler, noise_init=False, temperature=0.0)  # the realtime's
    model = S2Fusion(cfg, sp).train()
    batch = random_batch(cfg, b=3)
    cond, _ = model.condition(batch.features)
    t = torch.zeros(3, dtype=torch.long)
    noisy = torch.randn(3, cfg.window, 132)
    t2, x2 = model._prior_rows(t, noisy, cond, torch.ones(3, dtype=torch.bool))
    assert (t2 == sp.t_start).all() and not (t == t2).all()  # inputs not mutated
    assert model.prior.training  # its mode is restored
    with torch.no_grad():
        expected = model.prior.eval().sample(cond, None, 0, sp.temperature)
    torch.testing.assert_close(x2, expected)
    t3, x3 = model._prior_rows(t, noisy, cond, torch.tensor([True, False, True]))
    assert t3.tolist() == [sp.t_start, 0, sp.t_start]
    assert torch.equal(x3[1], noisy[1])

    model.train()
    model.zero_grad()
    loss, _ = model.loss("denoiser", batch, dataclasses.replace(run.train, prior_input=1.0))
    loss.backward()
    assert all(p.grad is None for p in model.prior.parameters())
    assert any(p.grad is not None for p in model.denoiser.parameters())


@pytest.mark.parametrize("key", ["prior_input", "cold_start"])
def test_training_fractions_are_checked(key: str) -> None:
    run = tiny_config()
    setattr(run.train, key, 1.5)
    with pytest.raises(ValueError, match=key):
        run.validate()
