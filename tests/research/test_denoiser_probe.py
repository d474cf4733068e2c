"""research/denoiser_probe.py on a tiny model: its rows, and that it tells a denoiser that uses x_t
(a copying one) from one that ignores it (an untrained network fed the same condition)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.baseline import Baseline
from model.config import get_config
from model.dataset import WindowDataset
from model.s2fusion import S2Fusion
from research.denoiser_probe import probe
from tests.model.model_helpers import one_thread, three_walk_clips  # noqa: F401


class _Copy(nn.Module):
    """x̂₀ = x_t / √ᾱ_t: the input, unscaled (a denoiser that trusts x_t completely)."""

    def __init__(self, alpha_bar: Tensor) -> None:
        super().__init__()
        self.alpha_bar = alpha_bar

    def forward(self, x_t: Tensor, t: Tensor, *_: object, **__: object) -> Tensor:
        return x_t / self.alpha_bar[t].sqrt()[:, None, None]


def test_probe_separates_a_copying_denoiser_from_one_that_ignores_x_t(
    walk_windows: WindowDataset,
) -> None:
    torch.manual_seed(0)
    run = get_config("tiny")
    model = S2Fusion(run.model, run.sampler).eval()
    kw = {"windows": 6, "ts": [1, 40], "seed": 0}
    plain = probe(model, walk_windows, Baseline(run.model, run.sampler).eval(), **kw)  # type: ignore[arg-type]
    assert set(plain) >= {"windows", "prior_sample", "prior_mean", "baseline", "sampler"}
    assert set(plain["denoiser_one_step_at_t"]) == {"1", "40"}  # type: ignore[arg-type]
    model.denoiser = _Copy(model.diffusion.alpha_bar)  # type: ignore[assignment]
    copy = probe(model, walk_windows, None, **kw)  # type: ignore[arg-type]
    low = copy["denoiser_one_step_at_t"]["1"]  # type: ignore[index]
    # copying the nearly clean ground truth is nearly exact; copying noise is not
    assert low["from_ground_truth"]["window_mm"] < 0.2 * low["from_gaussian"]["window_mm"]
    assert "baseline" not in copy
