"""VAE prior: shapes, KL, masking, determinism, and that a few steps of training lower its loss."""

from __future__ import annotations

import torch

from model.config import tiny
from model.prior import MotionPrior, kl_divergence
from model.s2fusion import S2Fusion
from tests.model.model_helpers import one_thread, random_batch  # noqa: F401

COND = 57


def test_shapes_and_deterministic_sample() -> None:
    prior = MotionPrior(tiny().model.prior, COND).eval()
    motion, cond = torch.randn(3, 16, 132), torch.randn(3, 16, COND)
    mu, logvar = prior.encode(motion, cond)
    assert mu.shape == logvar.shape == (3, tiny().model.prior.latent_dim)
    assert prior.decode(mu, cond).shape == (3, 16, 132)
    a = prior.sample(cond, torch.Generator().manual_seed(4))
    b = prior.sample(cond, torch.Generator().manual_seed(4))
    c = prior.sample(cond, torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_kl_is_zero_only_at_the_standard_normal() -> None:
    zero = torch.zeros(2, 8)
    assert float(kl_divergence(zero, zero)) == 0.0
    assert float(kl_divergence(zero + 0.5, zero)) > 0.0
    assert float(kl_divergence(zero, zero - 1.0)) > 0.0


def test_invalid_frames_do_not_reach_the_latent() -> None:
    prior = MotionPrior(tiny().model.prior, COND).eval()
    motion, cond = torch.randn(1, 16, 132), torch.randn(1, 16, COND)
    mask = torch.ones(1, 16, dtype=torch.bool)
    mask[:, :5] = False
    other = motion.clone()
    other[:, :5] = 100.0
    mu_a, _ = prior.encode(motion, cond, mask)
    mu_b, _ = prior.encode(other, cond, mask)
    torch.testing.assert_close(mu_a, mu_b)


def test_training_lowers_the_prior_loss() -> None:
    torch.manual_seed(0)
    run = tiny()
    model = S2Fusion(run.model, run.sampler)
    batch = random_batch(model.cfg, b=4)
    opt = torch.optim.AdamW(model.part_parameters("prior"), 3e-3)
    first, logs = model.loss("prior", batch, run.train)
    assert set(logs) == {"kl", "rec", "fk"}
    for _ in range(30):
        loss, _ = model.loss("prior", batch, run.train)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.8 * float(first.detach())
    # Only the prior's weights were asked for: the PAE is frozen while the prior trains.
    assert all(p.grad is None for p in model.pae.parameters())


def test_zero_temperature_decodes_the_mean_latent_whatever_the_seed() -> None:
    prior = MotionPrior(tiny().model.prior, COND).eval()
    cond = torch.randn(2, 16, COND)
    a = prior.sample(cond, torch.Generator().manual_seed(4), temperature=0.0)
    b = prior.sample(cond, torch.Generator().manual_seed(5), temperature=0.0)
    assert torch.equal(a, b)
    torch.testing.assert_close(a, prior.decode(torch.zeros(2, prior.latent_dim), cond))
