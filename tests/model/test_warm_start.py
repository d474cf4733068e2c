"""The denoiser's warm start from the baseline's transformer (model.warm_start)."""

from __future__ import annotations

import pytest
import torch

from model.baseline import Baseline
from model.config import FEATURE_DIM, MOTION_DIM, get_config, with_overrides
from model.s2fusion import S2Fusion
from model.warm_start import denoiser_from_baseline


def _pair() -> tuple[S2Fusion, Baseline]:
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model, base = S2Fusion(cfg).eval(), Baseline(cfg).eval()
    # Different standardisations: the copied embedding has to absorb the difference.
    model.set_feature_stats(torch.randn(FEATURE_DIM), torch.rand(FEATURE_DIM) + 0.5)
    base.set_feature_stats(torch.randn(FEATURE_DIM), torch.rand(FEATURE_DIM) + 0.5)
    return model, base


def test_the_frame_embedding_matches_the_baselines_for_the_same_raw_signal() -> None:
    model, base = _pair()
    denoiser_from_baseline(model, base)
    features = torch.randn(2, model.cfg.window, FEATURE_DIM)
    cond, _ = model.condition(features)
    x_t = torch.randn(2, model.cfg.window, MOTION_DIM)
    mine = model.denoiser.frame_in(torch.cat([x_t, cond], dim=-1))
    theirs = base.embed((features - base.feat_mean) / base.feat_std)
    torch.testing.assert_close(mine, theirs, atol=1e-5, rtol=1e-5)
    for name, value in base.encoder.state_dict().items():
        assert torch.equal(model.denoiser.encoder.state_dict()[name], value), name
    assert torch.equal(model.denoiser.out.weight, base.out.weight)


def test_the_new_inputs_start_with_no_effect() -> None:
    """x_t, the timestep and the scene feature do not move the output until training does."""
    model, base = _pair()
    denoiser_from_baseline(model, base)
    n = model.cfg.window
    cond, _ = model.condition(torch.randn(1, n, FEATURE_DIM))
    scene = torch.randn(1, model.cfg.scene.out_dim)
    with torch.no_grad():
        a = model.denoiser(torch.randn(1, n, MOTION_DIM), torch.tensor([5]), cond, scene)
        b = model.denoiser(torch.randn(1, n, MOTION_DIM), torch.tensor([30]), cond, 3 * scene)
    torch.testing.assert_close(a, b)
    # Before the copy the same change moves it: the check above can fail.
    fresh = S2Fusion(model.cfg).eval()
    with torch.no_grad():
        c = fresh.denoiser(torch.randn(1, n, MOTION_DIM), torch.tensor([5]), cond, scene)
        d = fresh.denoiser(torch.randn(1, n, MOTION_DIM), torch.tensor([30]), cond, 3 * scene)
    assert not torch.allclose(c, d)


def test_different_transformer_sizes_are_refused_by_name() -> None:
    cfg = get_config("tiny")
    wide = with_overrides(cfg, ["baseline.ff_dim=128"])
    with pytest.raises(ValueError, match="ff_dim is 128, the denoiser's 64"):
        denoiser_from_baseline(S2Fusion(cfg), Baseline(wide))
