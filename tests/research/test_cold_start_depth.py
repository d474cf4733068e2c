"""research/cold_start_depth.py on a tiny model: each k pads the window as the streaming sampler
does and hands the sampler that padding as its mask; the x_t swap is undone afterwards."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from torch import Tensor

from model.baseline import Baseline
from model.config import get_config
from model.dataset import WindowDataset
from model.s2fusion import S2Fusion
from research.cold_start_depth import depth_rows
from tests.model.model_helpers import one_thread, three_walk_clips  # noqa: F401


def test_rows_per_depth_with_the_padding_masked(
    walk_windows: WindowDataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    torch.manual_seed(0)
    run = get_config("tiny")
    model = S2Fusion(run.model, run.sampler).eval()
    n = model.cfg.window
    masks: list[Tensor] = []
    real = S2Fusion.sample

    def spy(self: S2Fusion, *args: Any, **kwargs: Any) -> Tensor:
        masks.append(kwargs["valid"])
        return real(self, *args, **kwargs)

    monkeypatch.setattr(S2Fusion, "sample", spy)
    prior_sample = model.prior.sample
    base = Baseline(run.model, run.sampler).eval()
    rows = depth_rows(model, walk_windows, base, [3, n], windows=4, last=2, seed=0)
    assert list(rows) == ["3", str(n)]
    assert set(rows["3"]) == {"s2fusion", "s2fusion_from_baseline", "prior_mean", "baseline"}
    # Two sampler calls per k (own prior, baseline's x_t), each masked to the k real frames.
    assert [int(m[0].sum()) for m in masks] == [3, 3, n, n]
    assert all(bool(m[:, -1].all()) for m in masks)
    assert model.prior.sample == prior_sample
    assert rows["3"]["s2fusion"] != rows[str(n)]["s2fusion"]
    with pytest.raises(ValueError, match="k must be in"):
        depth_rows(model, walk_windows, None, [0], windows=2, last=1, seed=0)
