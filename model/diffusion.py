"""Gaussian diffusion on motion windows: noise schedule, forward noising, and Algorithm 1 sampling.

Steps are indexed t = 0..T-1 (t = 0 is the least noisy level), ᾱ_t = Π_{i<=t} (1 − β_i).
Sampling (paper Algorithm 1, respaced): start from x_init (the prior's sample) noised to t_start,
then for K steps τ_1 = t_start > … > τ_K: x̂₀ = G(x_τ, τ); x̄₀ = x̂₀ − η ∇ℓ(x̂₀); re-noise x̄₀ to the
next τ with fresh noise. Known frames (inpainting) are overwritten in x_τ at every step with their
forward-noised values, and in the result with their values. All noise comes from one
torch.Generator, so a fixed seed gives a fixed result; or from one generator per batch row, so a
window's result does not depend on the windows it is batched with (`randn`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from model.config import DiffusionConfig

Predictor = Callable[[Tensor, Tensor], Tensor]  # (x_t, t (B,)) → x̂₀
GuidanceLoss = Callable[[Tensor], Tensor]  # x̂₀ → scalar loss
Generators = torch.Generator | Sequence[torch.Generator] | None  # one, or one per batch row


def randn(
    shape: tuple[int, ...], generator: Generators, dtype: torch.dtype | None = None
) -> Tensor:
    """Standard normal noise, drawn on the CPU (where the generators live) so that a seed gives
    the same numbers wherever the model runs. With one generator per row, row i comes from
    generator i alone: what that generator would draw for a batch of one."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, dtype=dtype)
    if len(generator) != shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}")
    row = (1, *shape[1:])
    return torch.cat([torch.randn(row, generator=g, dtype=dtype) for g in generator])


def make_betas(timesteps: int, schedule: str) -> Tensor:
    if schedule == "linear":
        scale = 1000.0 / timesteps
        return torch.linspace(scale * 1e-4, scale * 0.02, timesteps, dtype=torch.float64)
    if schedule == "cosine":  # Nichol & Dhariwal 2021
        s = 0.008
        x = torch.arange(timesteps + 1, dtype=torch.float64) / timesteps
        f = torch.cos((x + s) / (1 + s) * math.pi / 2).square()
        return (1.0 - f[1:] / f[:-1]).clamp(max=0.999)
    raise ValueError(f"unknown noise schedule {schedule!r}; expected 'cosine' or 'linear'")


def respaced_steps(t_start: int, steps: int) -> list[int]:
    """K evenly spaced steps from t_start down to t_start / K (the last denoising step)."""
    return [round(t_start * (steps - i) / steps) for i in range(steps)]


class Diffusion:
    def __init__(self, cfg: DiffusionConfig) -> None:
        self.cfg = cfg
        self.timesteps = cfg.timesteps
        alpha_bar = torch.cumprod(1.0 - make_betas(cfg.timesteps, cfg.schedule), dim=0)
        self.alpha_bar = alpha_bar.to(torch.float32)

    def _coef(self, t: Tensor, like: Tensor) -> tuple[Tensor, Tensor]:
        ab = self.alpha_bar.to(like.device)[t].to(like.dtype)
        ab = ab.reshape(-1, *([1] * (like.dim() - 1)))
        return ab.sqrt(), (1.0 - ab).sqrt()

    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """x_t = √ᾱ_t x₀ + √(1 − ᾱ_t) ε, for t (B,)."""
        a, s = self._coef(t, x0)
        return a * x0 + s * noise

    def sample_t(
        self,
        batch: int,
        generator: torch.Generator | None = None,
        focus: float = 0.0,
        focus_max: int = 0,
    ) -> Tensor:
        """Training timesteps: a `focus` fraction uniform in [0, focus_max], the rest in [0, T)."""
        t = torch.randint(0, self.timesteps, (batch,), generator=generator)
        if focus <= 0.0:
            return t
        low = torch.randint(0, focus_max + 1, (batch,), generator=generator)
        pick = torch.rand((batch,), generator=generator) < focus
        return torch.where(pick, low, t)

    def sample(
        self,
        predict: Predictor,
        x_init: Tensor,
        *,
        steps: int,
        t_start: int,
        guidance: GuidanceLoss | None = None,
        eta: float = 1.0,
        known: Tensor | None = None,
        known_mask: Tensor | None = None,
        generator: Generators = None,
        noise_init: bool = True,
    ) -> Tensor:
        """Algorithm 1 from x_init (B, N, D); known (B, N, D) with known_mask (B, N) bool;
        noise_init=False takes x_init itself as x at t_start (else it is noised there first)."""
        k, t0 = steps, t_start
        if not (0 < t0 < self.timesteps and 1 <= k <= t0):
            raise ValueError(f"need 0 < t_start < {self.timesteps} and 1 <= steps <= t_start")
        if (known is None) != (known_mask is None):
            raise ValueError("known and known_mask go together")
        b = x_init.shape[0]
        keep = None if known_mask is None else known_mask[..., None].to(x_init.dtype)

        def noise() -> Tensor:
            return randn(tuple(x_init.shape), generator, x_init.dtype).to(x_init)

        plan = respaced_steps(t0, k)
        x = x_init
        if noise_init:
            x = self.q_sample(x_init, torch.full((b,), plan[0], device=x_init.device), noise())
        x0 = x_init
        for i, tau in enumerate(plan):
            t = torch.full((b,), tau, device=x_init.device)
            if known is not None and keep is not None:
                x = keep * self.q_sample(known, t, noise()) + (1.0 - keep) * x
            with torch.no_grad():
                x0 = predict(x, t)
            if guidance is not None:
                x0 = apply_guidance(x0, guidance, eta)
            if i + 1 < len(plan):
                x = self.q_sample(x0, torch.full((b,), plan[i + 1], device=x.device), noise())
        if known is not None and keep is not None:
            x0 = keep * known + (1.0 - keep) * x0
        return x0


def apply_guidance(x0: Tensor, loss_fn: GuidanceLoss, eta: float) -> Tensor:
    """x̄₀ = x̂₀ − η ∇_{x̂₀} ℓ(x̂₀)."""
    with torch.enable_grad():
        x = x0.detach().requires_grad_(True)
        loss = loss_fn(x)
        if not loss.requires_grad:  # nothing in reach: no correction
            return x0
        (grad,) = torch.autograd.grad(loss, x)
    return (x0 - eta * grad).detach()
