"""Periodic autoencoder (DeepPhase, Starke et al. 2022) over the 54-d tracker signal.

Encoder: Conv1d over time → h latent curves. Per curve, an FFT gives amplitude A, frequency F (the
power-weighted mean of the non-DC bins, Hz) and offset B (the DC term); a per-channel linear layer
gives (s_x, s_y) and the phase S = atan2(s_y, s_x) / 2π (in cycles). The curves are rebuilt as
A·sin(2π(F·t − S)) + B (t in seconds, centred on the window) and a Conv1d decoder maps them back to
the signal. The rebuilt curves (B, N, h) are the condition features; [sin 2πS, cos 2πS, A] the
phase features of the phase-matching loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from model.config import FEATURE_DIM, PaeConfig


@dataclass
class PhaseParams:
    """Per-channel periodic parameters, each (B, h)."""

    amplitude: Tensor
    frequency: Tensor
    offset: Tensor
    phase: Tensor  # cycles, in (-0.5, 0.5]


class PeriodicAutoencoder(nn.Module):
    freqs: Tensor
    time: Tensor
    dft_cos: Tensor
    dft_sin: Tensor

    def __init__(self, cfg: PaeConfig, window: int, fps: float, in_dim: int = FEATURE_DIM) -> None:
        super().__init__()
        self.window, self.fps, self.channels = window, fps, cfg.channels
        pad = cfg.kernel // 2
        # No batch norm (DeepPhase has one): the same module then behaves identically in training,
        # under guidance and on a batch of one window, with no running statistics to drift.
        self.encoder = nn.Sequential(
            nn.Conv1d(in_dim, cfg.hidden, cfg.kernel, padding=pad),
            nn.ELU(),
            nn.Conv1d(cfg.hidden, cfg.channels, cfg.kernel, padding=pad),
        )
        # One (s_x, s_y) head per channel over that channel's curve (grouped conv = per-channel FC).
        self.phase_fc = nn.Conv1d(cfg.channels, 2 * cfg.channels, window, groups=cfg.channels)
        self.decoder = nn.Sequential(
            nn.Conv1d(cfg.channels, cfg.hidden, cfg.kernel, padding=pad),
            nn.ELU(),
            nn.Conv1d(cfg.hidden, in_dim, cfg.kernel, padding=pad),
        )
        freqs = torch.fft.rfftfreq(window, d=1.0 / fps)[1:]  # Hz, DC excluded
        t = (torch.arange(window, dtype=torch.float32) - (window - 1) / 2) / fps  # seconds, centred
        self.register_buffer("freqs", freqs, persistent=False)
        self.register_buffer("time", t, persistent=False)
        # The rFFT's bins as two real matrices (N, N//2 + 1), for graph runtimes (ONNX has no
        # complex values); same numbers up to float rounding.
        k = torch.arange(window // 2 + 1, dtype=torch.float64)
        n = torch.arange(window, dtype=torch.float64)
        angle = 2.0 * math.pi * n[:, None] * k[None] / window
        self.register_buffer("dft_cos", torch.cos(angle).float(), persistent=False)
        self.register_buffer("dft_sin", torch.sin(angle).float(), persistent=False)

    def _check(self, signal: Tensor) -> None:
        if signal.dim() != 3 or signal.shape[1] != self.window:
            raise ValueError(
                f"PAE expects (B, {self.window}, C) signals, got {tuple(signal.shape)}"
            )

    def _spectrum(self, curves: Tensor, real_dft: bool) -> tuple[Tensor, Tensor]:
        """Power of the non-DC bins (B, h, N//2) and the DC term (B, h) of curves (B, h, N):
        by torch's rFFT, or with real_dft by two matrix products (exportable to ONNX)."""
        if not real_dft:
            spec = torch.fft.rfft(curves, dim=-1)
            return spec[..., 1:].abs().square(), spec[..., 0].real
        real, imag = curves @ self.dft_cos, curves @ self.dft_sin
        return real[..., 1:].square() + imag[..., 1:].square(), real[..., 0]

    def params(self, signal: Tensor, *, real_dft: bool = False) -> PhaseParams:
        """Periodic parameters of a signal (B, N, C); real_dft: see `_spectrum`."""
        self._check(signal)
        curves = self.encoder(signal.transpose(1, 2))  # (B, h, N)
        power, dc = self._spectrum(curves, real_dft)
        total = power.sum(-1).clamp_min(1e-8)
        frequency = (power * self.freqs).sum(-1) / total
        amplitude = 2.0 * total.sqrt() / self.window
        offset = dc / self.window
        sxy = self.phase_fc(curves).reshape(-1, self.channels, 2)
        phase = torch.atan2(sxy[..., 1], sxy[..., 0]) / (2.0 * math.pi)
        return PhaseParams(amplitude, frequency, offset, phase)

    def curves(self, p: PhaseParams) -> Tensor:
        """Rebuilt periodic curves (B, h, N)."""
        arg = p.frequency[..., None] * self.time - p.phase[..., None]
        return p.amplitude[..., None] * torch.sin(2.0 * math.pi * arg) + p.offset[..., None]

    def forward(self, signal: Tensor) -> Tensor:
        """Reconstruction (B, N, C) of a signal (B, N, C)."""
        return self.decoder(self.curves(self.params(signal))).transpose(1, 2)

    def loss(self, signal: Tensor) -> Tensor:
        return (self(signal) - signal).square().mean()

    def features(self, signal: Tensor, *, real_dft: bool = False) -> Tensor:
        """Periodic alignment features (B, N, h): the condition appended to the tracker signal."""
        return self.curves(self.params(signal, real_dft=real_dft)).transpose(1, 2)

    def phase_features(self, signal: Tensor) -> Tensor:
        """[sin 2πS, cos 2πS, A] (B, 3h) for phase matching."""
        p = self.params(signal)
        angle = 2.0 * math.pi * p.phase
        return torch.cat([torch.sin(angle), torch.cos(angle), p.amplitude], dim=-1)
