"""Start S²Fusion's denoiser from a trained regression baseline's transformer.

On this project's CPU budget a denoiser trained from scratch ends up a worse regressor of the
tracker signal than the baseline trained as long (docs/training.md). Starting it from the
baseline's weights, its own training has only to learn what its other inputs add: the noisy
motion x_t (the prior's sample at inference), the PAE features and the scene token.

The copy is exact where the two networks share a role: the frame embedding's tracker-signal
columns (re-expressed for the denoiser's feature statistics), the transformer stack and the
output layer. The columns for x_t and the PAE features start at zero, and so do the last layers
of the timestep and scene tokens, so that changes in the new inputs start with no effect on
the output. The two extra tokens still take attention, so the copy is not exactly the baseline's
function (on the shipped pair it starts 5 mm behind it; docs/training.md).
"""

from __future__ import annotations

import torch
from torch import nn

from model.baseline import Baseline
from model.config import FEATURE_DIM, MOTION_DIM
from model.s2fusion import S2Fusion


def check_compatible(model: S2Fusion, baseline: Baseline) -> None:
    """Raise ValueError naming the first size that differs between the two transformers."""
    d, b = model.cfg.denoiser, baseline.cfg.baseline
    pairs = {
        "d_model": (d.d_model, b.d_model),
        "n_layers": (d.n_layers, b.n_layers),
        "n_heads": (d.n_heads, b.n_heads),
        "ff_dim": (d.ff_dim, b.ff_dim),
    }
    for name, (mine, theirs) in pairs.items():
        if mine != theirs:
            raise ValueError(
                f"the baseline's {name} is {theirs}, the denoiser's {mine}: "
                "a warm start needs the same transformer sizes"
            )
    if d.activation != "gelu":  # the baseline's stack is always GELU
        raise ValueError(f"the denoiser's activation is {d.activation!r}; the baseline's is gelu")


def denoiser_from_baseline(model: S2Fusion, baseline: Baseline) -> None:
    """Overwrite `model`'s denoiser with `baseline`'s transformer (in place, no gradient)."""
    check_compatible(model, baseline)
    den = model.denoiser
    with torch.no_grad():
        weight, bias = _embedding_for(model, baseline)
        full = torch.zeros_like(den.frame_in.weight)  # columns: [x_t | signal | PAE]
        full[:, MOTION_DIM : MOTION_DIM + FEATURE_DIM] = weight
        den.frame_in.weight.copy_(full)
        den.frame_in.bias.copy_(bias)
        den.encoder.load_state_dict(baseline.encoder.state_dict())
        den.out.load_state_dict(baseline.out.state_dict())
        last_time = den.time_mlp[-1]
        assert isinstance(last_time, nn.Linear)
        for layer in (last_time, den.scene_in):
            if layer is not None:
                layer.weight.zero_()
                layer.bias.zero_()


def _embedding_for(model: S2Fusion, baseline: Baseline) -> tuple[torch.Tensor, torch.Tensor]:
    """The baseline's embedding W·(f − m_b)/s_b + c rewritten for the denoiser's standardisation
    (f − m)/s, so that it gives the same output for the same raw signal f."""
    w, c = baseline.embed.weight, baseline.embed.bias
    scale = model.feat_std / baseline.feat_std
    shift = (model.feat_mean - baseline.feat_mean) / baseline.feat_std
    return w * scale, c + w @ shift
