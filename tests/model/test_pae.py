"""Periodic autoencoder: shapes, and recovery of frequency and phase of sinusoids once trained."""

from __future__ import annotations

import math

import torch

from model.config import PaeConfig
from model.pae import PeriodicAutoencoder
from tests.model.model_helpers import one_thread  # noqa: F401

N, FPS, C = 60, 30.0, 12


def _sinusoids(b: int, gen: torch.Generator, mix: torch.Tensor):
    """Signals (b, N, C): one sinusoid sin(2π(f t − s)) seen through a fixed channel mixing."""
    f = 1.0 + 2.0 * torch.rand(b, generator=gen)
    s = torch.rand(b, generator=gen)
    t = (torch.arange(N) - (N - 1) / 2) / FPS
    x = torch.sin(2 * math.pi * (f[:, None] * t - s[:, None]))
    return x[:, :, None] * mix, f, s


def test_shapes() -> None:
    pae = PeriodicAutoencoder(PaeConfig(channels=3, hidden=8, kernel=5), N, FPS, in_dim=C)
    x = torch.randn(4, N, C)
    assert pae(x).shape == (4, N, C)
    assert pae.features(x).shape == (4, N, 3)
    assert pae.phase_features(x).shape == (4, 9)
    p = pae.params(x)
    assert ((p.phase > -0.5) & (p.phase <= 0.5)).all()
    assert (p.frequency >= 0).all() and (p.frequency <= FPS / 2).all()


def test_recovers_frequency_and_phase_of_sinusoids() -> None:
    torch.manual_seed(0)
    mix = torch.randn(C)
    pae = PeriodicAutoencoder(PaeConfig(channels=2, hidden=16, kernel=9), N, FPS, in_dim=C)
    opt = torch.optim.Adam(pae.parameters(), 3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(250):
        x, _, _ = _sinusoids(32, gen, mix)
        loss = pae.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.05
    x, f, s = _sinusoids(200, torch.Generator().manual_seed(5), mix)
    with torch.no_grad():
        p = pae.params(x)
    c = int(p.amplitude.mean(0).argmax())  # the channel that carries the sinusoid
    assert (p.frequency[:, c] - f).abs().mean() < 0.1  # Hz
    # The learned phase equals the true one up to a constant shift (a sign flip of the latent
    # curve is a shift of half a cycle): the phase differences are concentrated on the circle.
    coherence = torch.exp(2j * math.pi * (p.phase[:, c] - s).to(torch.complex64)).mean().abs()
    assert coherence > 0.95
    # ...which an untrained PAE does not do.
    fresh = PeriodicAutoencoder(PaeConfig(channels=2, hidden=16, kernel=9), N, FPS, in_dim=C)
    with torch.no_grad():
        q = fresh.params(x)
    worst = min(
        torch.exp(2j * math.pi * (q.phase[:, k] - s).to(torch.complex64)).mean().abs()
        for k in range(2)
    )
    assert worst < coherence
