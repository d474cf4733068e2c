"""Building blocks shared by the networks: a pre-norm transformer stack and sinusoidal encodings."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def transformer_stack(
    d_model: int, n_layers: int, n_heads: int, ff_dim: int, dropout: float, activation: str
) -> nn.TransformerEncoder:
    """Standard pre-norm encoder layers (residual around attention and around the feed-forward),
    with the final LayerNorm a pre-norm stack needs. Batch first."""
    layer = nn.TransformerEncoderLayer(
        d_model,
        n_heads,
        dim_feedforward=ff_dim,
        dropout=dropout,
        activation=activation,
        batch_first=True,
        norm_first=True,
    )
    return nn.TransformerEncoder(
        layer, n_layers, norm=nn.LayerNorm(d_model), enable_nested_tensor=False
    )


def encode_tail(
    stack: nn.TransformerEncoder, x: Tensor, start: int = 0, pad: Tensor | None = None
) -> Tensor:
    """`stack(x, src_key_padding_mask=pad)[:, start:]` (batch first; pad (B, S) True on tokens
    nobody attends), at inference with its LAST layer run for those rows only: the other rows'
    outputs feed nothing, so that layer's feed-forward and projections for them are skipped. Same
    numbers up to float rounding; start 0 is the plain stack."""
    if start == 0 or stack.training:
        return stack(x, src_key_padding_mask=pad)[:, start:]
    *first, last = stack.layers
    for layer in first:
        x = layer(x, src_key_padding_mask=pad)
    if not last.norm_first:
        raise ValueError("encode_tail supports pre-norm layers only")
    h = last.norm1(x)
    attn = last.self_attn(h[:, start:], h, h, key_padding_mask=pad, need_weights=False)[0]
    y = x[:, start:] + attn
    y = y + last.linear2(last.activation(last.linear1(last.norm2(y))))
    return y if stack.norm is None else stack.norm(y)


def zero_head(tail: Tensor, start: int) -> Tensor:
    """(B, M, D) frames start.. → (B, start + M, D) with zeros before them."""
    if start == 0:
        return tail
    return torch.cat([tail.new_zeros(tail.shape[0], start, tail.shape[2]), tail], dim=1)


def sinusoidal(positions: Tensor, dim: int) -> Tensor:
    """Sinusoidal encoding (..., dim) of real positions (...) (timesteps or frame indices)."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half
    )
    angles = positions.to(torch.float32)[..., None] * freqs
    enc = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)
    if dim % 2:
        enc = torch.cat([enc, torch.zeros_like(enc[..., :1])], dim=-1)
    return enc


def frame_positions(n: int, dim: int, device: torch.device | None = None) -> Tensor:
    """(n, dim) encoding of frame indices 0..n-1."""
    return sinusoidal(torch.arange(n, device=device), dim)


def masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of `values` (B, N, ...) over valid frames (mask (B, N) bool) and all other dims."""
    if mask is None:
        return values.mean()
    w = mask.to(values.dtype).reshape(*mask.shape, *([1] * (values.dim() - mask.dim())))
    w = w.expand_as(values)
    return (values * w).sum() / w.sum().clamp_min(1.0)
