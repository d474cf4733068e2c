"""Conditional VAE motion prior (paper §3.1, appendix A.1).

Encoder: transformer over frame tokens [motion ‖ condition] plus two learned query tokens whose
outputs are μ and log σ² of z. Decoder: transformer over condition tokens, each shifted by a
projection of z, → motion. At inference only the decoder runs, with z ~ N(0, I).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.config import MOTION_DIM, PriorConfig
from model.diffusion import Generators, randn
from model.layers import encode_tail, frame_positions, transformer_stack, zero_head


class MotionPrior(nn.Module):
    def __init__(self, cfg: PriorConfig, cond_dim: int) -> None:
        super().__init__()
        d = cfg.d_model
        self.latent_dim = cfg.latent_dim
        self.enc_in = nn.Linear(MOTION_DIM + cond_dim, d)
        self.dist_tokens = nn.Parameter(torch.randn(2, d) * 0.02)
        self.encoder = transformer_stack(
            d, cfg.enc_layers, cfg.n_heads, cfg.ff_dim, cfg.dropout, cfg.activation
        )
        self.to_mu = nn.Linear(d, cfg.latent_dim)
        self.to_logvar = nn.Linear(d, cfg.latent_dim)
        self.dec_in = nn.Linear(cond_dim, d)
        self.z_in = nn.Linear(cfg.latent_dim, d)
        self.decoder = transformer_stack(
            d, cfg.dec_layers, cfg.n_heads, cfg.ff_dim, cfg.dropout, cfg.activation
        )
        self.out = nn.Linear(d, MOTION_DIM)

    def encode(
        self, motion: Tensor, cond: Tensor, mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """μ, log σ² (B, latent) of q(z | motion, condition); invalid frames are not attended."""
        b, n, _ = motion.shape
        tokens = self.enc_in(torch.cat([motion, cond], dim=-1))
        tokens = tokens + frame_positions(n, tokens.shape[-1], tokens.device)
        seq = torch.cat([self.dist_tokens.expand(b, -1, -1), tokens], dim=1)
        pad = None
        if mask is not None:
            pad = torch.cat([mask.new_ones(b, 2), mask], dim=1).logical_not()
        h = self.encoder(seq, src_key_padding_mask=pad)
        return self.to_mu(h[:, 0]), self.to_logvar(h[:, 1]).clamp(-20.0, 10.0)

    def decode(self, z: Tensor, cond: Tensor, start: int = 0) -> Tensor:
        """Motion (B, N, 132) from z (B, latent) and the condition (B, N, C). With `start` > 0
        (inference) frames before it are left zero: only frames from `start` on are computed."""
        n = cond.shape[1]
        tokens = self.dec_in(cond) + self.z_in(z)[:, None, :]
        tokens = tokens + frame_positions(n, tokens.shape[-1], tokens.device)
        return zero_head(self.out(encode_tail(self.decoder, tokens, start)), start)

    def sample(
        self, cond: Tensor, generator: Generators = None, start: int = 0, temperature: float = 1.0
    ) -> Tensor:
        """Inference: z ~ N(0, τ² I) (one generator, or one per row), decoded under the condition.
        The noise is drawn whatever τ, so the generators advance alike."""
        z = randn((cond.shape[0], self.latent_dim), generator).to(cond) * temperature
        return self.decode(z, cond, start)

    def forward(
        self, motion: Tensor, cond: Tensor, mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Reconstruction through a reparameterised z, with μ and log σ²."""
        mu, logvar = self.encode(motion, cond, mask)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        return self.decode(z, cond), mu, logvar


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(μ, σ²) ‖ N(0, I)), summed over the latent, averaged over the batch."""
    return (0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(-1)).mean()
