"""Config round trip and validation; Batch shape checks."""

from __future__ import annotations

import json

import pytest
import torch

from model.batch import Batch
from model.config import CONFIGS, S2FusionConfig, get_config, paper, realtime, with_overrides


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_round_trip_through_json(name: str) -> None:
    cfg = get_config(name)
    again = S2FusionConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


def test_paper_sizes() -> None:
    cfg = paper()
    assert (cfg.denoiser.d_model, cfg.denoiser.n_layers, cfg.denoiser.n_heads) == (256, 8, 4)
    assert cfg.denoiser.ff_dim == 1024 and cfg.denoiser.activation == "gelu"
    assert cfg.prior.enc_layers == 9 and cfg.prior.d_model == 256
    assert cfg.window == 120 and cfg.diffusion.timesteps == 1000
    assert (cfg.train.w_kl, cfg.train.w_rec, cfg.train.w_fk) == (0.002, 1.0, 0.5)
    g = cfg.guidance
    assert (g.k, g.radius, g.alpha, g.beta, g.eta) == (4, 0.02, 0.1, 0.01, 1.0)
    assert realtime().denoiser.d_model < cfg.denoiser.d_model


def test_from_dict_names_bad_key() -> None:
    data = paper().to_dict()
    data["denoiser"]["n_layer"] = 3
    with pytest.raises(ValueError, match=r"config\.denoiser: unknown key"):
        S2FusionConfig.from_dict(data)
    data = paper().to_dict()
    data["guidance"]["phase"] = "yes"
    with pytest.raises(ValueError, match=r"config\.guidance\.phase: expected a boolean"):
        S2FusionConfig.from_dict(data)
    data = paper().to_dict()
    data["diffusion"]["schedule"] = "quadratic"
    with pytest.raises(ValueError, match=r"config\.diffusion\.schedule"):
        S2FusionConfig.from_dict(data)


def test_validation() -> None:
    data = paper().to_dict()
    data["diffusion"]["t_start"] = 1000
    with pytest.raises(ValueError, match="t_start"):
        S2FusionConfig.from_dict(data)
    with pytest.raises(ValueError, match="unknown config"):
        get_config("huge")
    for key, bad in (("t_focus", 1.5), ("t_focus_max", 1000)):
        data = paper().to_dict()
        data["train"][key] = bad
        with pytest.raises(ValueError, match=f"train.{key}"):
            S2FusionConfig.from_dict(data)
    data = paper().to_dict()
    data["prior"]["temperature"] = -0.5
    with pytest.raises(ValueError, match=r"prior\.temperature"):
        S2FusionConfig.from_dict(data)


def _batch(b: int = 2, n: int = 5) -> Batch:
    return Batch(
        features=torch.zeros(b, n, 54),
        motion=torch.zeros(b, n, 132),
        joints=torch.zeros(b, n, 22, 3),
        root=torch.zeros(b, n, 3),
        scene_points=torch.zeros(b, 7, 3),
        mask=torch.ones(b, n, dtype=torch.bool),
    )


def test_batch_checks_shapes_and_collates() -> None:
    b = _batch()
    assert (b.batch_size, b.window) == (2, 5)
    both = Batch.collate([b, b.to("cpu")])
    assert both.features.shape == (4, 5, 54) and both.scene_points is not None
    with pytest.raises(ValueError, match=r"Batch\.motion"):
        Batch(b.features, torch.zeros(2, 5, 131), b.joints, b.root, None, b.mask)
    with pytest.raises(ValueError, match=r"Batch\.mask: expected dtype bool"):
        Batch(b.features, b.motion, b.joints, b.root, None, b.mask.float())


def test_overrides_set_nested_settings_and_reject_unknown_keys() -> None:
    cfg = with_overrides(get_config("realtime"), ["use_scene=false", "guidance.beta=0.02"])
    assert cfg.use_scene is False and cfg.guidance.beta == 0.02
    assert get_config("realtime").use_scene is True  # the named config is untouched
    for bad, msg in [
        ("use_scen=false", "no setting 'use_scen'"),
        ("guidance=1", "no setting 'guidance'"),
        ("nope.x=1", "no section 'nope'"),
        ("use_scene=3", "expected a boolean"),
        ("stride=0", "stride must be"),
        ("stride", "expected KEY=VALUE"),
    ]:
        with pytest.raises(ValueError, match=msg):
            with_overrides(cfg, [bad])
