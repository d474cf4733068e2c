"""Conditional denoiser G(x_t, t, c) → x̂₀ (paper §3.3).

A pre-norm transformer encoder over N frame tokens built from [noisy motion ‖ condition] (the
condition: normalised tracker signal ‖ PAE features), preceded by a timestep token and, when the
scene is used, a scene token from the scene encoder's feature. Predicts the clean motion.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.config import MOTION_DIM, DenoiserConfig
from model.layers import encode_tail, frame_positions, sinusoidal, transformer_stack, zero_head


class Denoiser(nn.Module):
    def __init__(self, cfg: DenoiserConfig, cond_dim: int, scene_dim: int | None) -> None:
        super().__init__()
        d = cfg.d_model
        self.d_model = d
        self.frame_in = nn.Linear(MOTION_DIM + cond_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.scene_in = nn.Linear(scene_dim, d) if scene_dim is not None else None
        self.encoder = transformer_stack(
            d, cfg.n_layers, cfg.n_heads, cfg.ff_dim, cfg.dropout, cfg.activation
        )
        self.out = nn.Linear(d, MOTION_DIM)

    def tokens(
        self, x_t: Tensor, t: Tensor, cond: Tensor, scene_feature: Tensor | None
    ) -> tuple[Tensor, int]:
        """The encoder's input (B, n_extra + N, d): timestep token, scene token (when built
        with one), then the frame tokens; and n_extra."""
        n = x_t.shape[1]
        frames = self.frame_in(torch.cat([x_t, cond], dim=-1))
        frames = frames + frame_positions(n, self.d_model, frames.device)
        tokens = [self.time_mlp(sinusoidal(t, self.d_model))[:, None, :]]
        if self.scene_in is not None:
            if scene_feature is None:
                raise ValueError("this denoiser was built with a scene token: pass scene_feature")
            tokens.append(self.scene_in(scene_feature)[:, None, :])
        return torch.cat([*tokens, frames], dim=1), len(tokens)

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        cond: Tensor,
        scene_feature: Tensor | None = None,
        mask: Tensor | None = None,
        start: int = 0,
    ) -> Tensor:
        """x_t (B, N, 132), t (B,) integer steps, cond (B, N, C), scene_feature (B, S) → x̂₀.

        mask (B, N) True on valid frames: the others are not attended (training's short clips,
        the sampler's cold-start padding). start > 0 (inference): frames before it are left zero,
        only later ones computed.
        """
        b = x_t.shape[0]
        seq, n_extra = self.tokens(x_t, t, cond, scene_feature)
        pad = None
        if mask is not None:
            pad = torch.cat([mask.new_ones(b, n_extra), mask], dim=1).logical_not()
        h = encode_tail(self.encoder, seq, n_extra + start, pad)
        return zero_head(self.out(h), start)
