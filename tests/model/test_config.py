"""Config round trip and validation; Batch shape checks."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from model.batch import Batch
from model.config import (
    CONFIGS,
    RunConfig,
    SamplerConfig,
    from_dict,
    get_config,
    paper,
    parse_pairs,
    realtime,
    setting_keys,
    tiny,
    with_overrides,
    with_values,
)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_round_trip_through_json(name: str) -> None:
    cfg = get_config(name)
    again = RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    assert set(cfg.to_dict()) == {"model", "sampler", "train"} and cfg.name == name
    raw = json.loads(json.dumps(dataclasses.asdict(cfg.sampler)))
    assert from_dict(SamplerConfig, raw, "sampler") == cfg.sampler


def test_paper_sizes() -> None:
    cfg = paper()
    m = cfg.model
    assert (m.denoiser.d_model, m.denoiser.n_layers, m.denoiser.n_heads) == (256, 8, 4)
    assert m.denoiser.ff_dim == 1024 and m.denoiser.activation == "gelu"
    assert m.prior.enc_layers == 9 and m.prior.d_model == 256
    assert m.window == 120 and m.diffusion.timesteps == 1000
    assert (cfg.train.w_kl, cfg.train.w_rec, cfg.train.w_fk) == (0.002, 1.0, 0.5)
    g = cfg.sampler.guidance
    assert (g.k, g.radius, g.alpha, g.beta, g.eta) == (4, 0.02, 0.1, 0.01, 1.0)
    assert realtime().model.denoiser.d_model < m.denoiser.d_model


def test_from_dict_names_bad_key() -> None:
    data = paper().to_dict()
    data["model"]["denoiser"]["n_layer"] = 3
    with pytest.raises(ValueError, match=r"config\.model\.denoiser: unknown key"):
        RunConfig.from_dict(data)
    data = paper().to_dict()
    data["sampler"]["guidance"]["phase"] = "yes"
    with pytest.raises(ValueError, match=r"config\.sampler\.guidance\.phase: expected a boolean"):
        RunConfig.from_dict(data)
    data = paper().to_dict()
    data["model"]["diffusion"]["schedule"] = "quadratic"
    with pytest.raises(ValueError, match=r"config\.model\.diffusion\.schedule"):
        RunConfig.from_dict(data)


def test_validation() -> None:
    data = paper().to_dict()
    data["sampler"]["t_start"] = 1000
    with pytest.raises(ValueError, match="t_start"):
        RunConfig.from_dict(data)
    with pytest.raises(ValueError, match="unknown config"):
        get_config("huge")
    for key, bad in (("t_focus", 1.5), ("t_focus_max", 1000)):
        data = paper().to_dict()
        data["train"][key] = bad
        with pytest.raises(ValueError, match=f"train.{key}"):
            RunConfig.from_dict(data)
    data = paper().to_dict()
    data["sampler"]["temperature"] = -0.5
    with pytest.raises(ValueError, match="temperature must be >= 0"):
        RunConfig.from_dict(data)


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
    cfg = with_overrides(
        get_config("realtime"),
        ["model.use_scene=false", "sampler.guidance.beta=0.02", "train.lr=0.1"],
    )
    assert cfg.model.use_scene is False and cfg.sampler.guidance.beta == 0.02
    assert cfg.train.lr == 0.1
    assert get_config("realtime").model.use_scene is True  # the named config is untouched
    for bad, msg in [
        ("model.use_scen=false", "no setting 'use_scen'"),
        ("sampler.guidance=1", "no setting 'guidance'"),
        ("nope.x=1", "no section 'nope'"),
        ("model.use_scene=3", "expected a boolean"),
        ("sampler.stride=0", "stride must be"),
        ("sampler.stride=200", r"stride must be in \[1, window=120\]"),  # checked on the model
        ("train.mirror=2", r"train\.mirror must be in \[0, 1\]"),
        ("stride", "expected KEY=VALUE"),
    ]:
        with pytest.raises(ValueError, match=msg):
            with_overrides(cfg, [bad])


def test_overrides_of_the_sampler_settings_alone() -> None:
    sp = tiny().sampler
    new = with_overrides(sp, ["stride=1", "guidance.phase=off", "temperature=0.5"])
    assert isinstance(new, SamplerConfig)
    assert (new.stride, new.guidance.phase, new.temperature) == (1, False, 0.5)
    assert new.guidance.penetration is True and new.steps == sp.steps  # untouched
    assert (sp.stride, sp.guidance.phase) == (4, True)  # frozen: the original is as it was
    assert sp.guided and not sp.unguided().guided and sp.unguided().stride == sp.stride
    with pytest.raises(dataclasses.FrozenInstanceError):
        sp.stride = 2  # type: ignore[misc]
    with pytest.raises(ValueError, match="steps must be in"):
        with_overrides(sp, ["steps=41"])  # more steps than t_start
    # An unknown key's error names the settings there are (a section by its prefix).
    with pytest.raises(ValueError, match=r"override 'strid': no setting 'strid' \(") as e:
        with_overrides(sp, ["strid=1"])
    known = str(e.value).split("(settings here: ")[1].rstrip(")").split(", ")
    assert known[:2] == ["stride", "steps"] and "align_feet" in known and "guidance.…" in known
    with pytest.raises(ValueError, match=r"settings here: model\.…, sampler\.…, train\.…"):
        with_overrides(tiny(), ["use_scene=false"])  # a run config's keys name their section
    with pytest.raises(ValueError, match=r"no setting 'lrr' \(settings here: lr, weight_decay"):
        with_overrides(tiny(), ["train.lrr=0.1"])


def test_pairs_values_and_setting_keys() -> None:
    assert parse_pairs(["stride=1", "guidance.phase=off", "use_prior=on", "x = 0.5"]) == {
        "stride": 1, "guidance.phase": False, "use_prior": True, "x": 0.5,
    }  # fmt: skip
    assert parse_pairs(['name="a"', "name2=tiny-no-scene"]) == {
        "name": "a", "name2": "tiny-no-scene",
    }  # fmt: skip
    assert with_values(tiny().sampler, {"guidance.k": 8}).guidance.k == 8
    keys = setting_keys(SamplerConfig())
    assert keys[:2] == ["stride", "steps"] and "guidance.penetration" in keys
    assert "model.scene.n_points" in setting_keys(tiny()) and "train.lr" in setting_keys(tiny())
