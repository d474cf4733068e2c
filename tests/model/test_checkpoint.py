"""Checkpoints: round trip to identical outputs; clear errors for bad files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch

from model.baseline import Baseline
from model.checkpoint import VERSION, load_checkpoint, run_config, save_checkpoint, weights_hash
from model.config import RunConfig, tiny
from model.s2fusion import S2Fusion
from tests.model.model_helpers import one_thread, random_batch  # noqa: F401

TINY = tiny()


def _model() -> S2Fusion:
    torch.manual_seed(0)
    model = S2Fusion(TINY.model, TINY.sampler)
    model.set_feature_stats(torch.full((54,), 0.5), torch.full((54,), 2.0))
    return model.eval()


def test_round_trip_same_outputs(tmp_path: Path) -> None:
    model = _model()
    path = tmp_path / "m.pt"
    digest = save_checkpoint(
        path, model, data={"clips": 3, "source": "test"}, meta={"step": 5}, train=TINY.train
    )
    loaded, meta = load_checkpoint(path)
    assert isinstance(loaded, S2Fusion) and not loaded.training
    assert meta["sha256"] == digest == weights_hash(loaded.state_dict())
    assert meta["data"] == {"clips": 3, "source": "test"} and meta["meta"] == {"step": 5}
    assert meta["version"] == VERSION == 2
    assert meta["config"] == RunConfig(model.cfg, model.sampling, TINY.train).to_dict()
    assert run_config(meta) == TINY and loaded.sampling == model.sampling
    assert meta["normalization"]["feature_std"] == [2.0] * 54
    batch = random_batch(model.cfg, b=1)
    outs = [
        m.sample(batch.features, batch.scene_points, generator=torch.Generator().manual_seed(1))
        for m in (model, loaded)
    ]
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


def test_baseline_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Baseline(TINY.model, TINY.sampler).eval()
    save_checkpoint(tmp_path / "b.pt", model, train=TINY.train)
    loaded, meta = load_checkpoint(tmp_path / "b.pt")
    assert isinstance(loaded, Baseline) and meta["kind"] == "baseline"
    x = torch.randn(1, 16, 54)
    torch.testing.assert_close(model.predict(x), loaded.predict(x))


def test_missing_and_corrupt_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "none.pt")
    path = tmp_path / "m.pt"
    save_checkpoint(path, _model(), train=TINY.train)
    raw = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"cut\.pt: not a readable checkpoint"):
        load_checkpoint(tmp_path / "cut.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an s2stream checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def _tamper(path: Path, edit: Callable[[dict[str, Any]], object]) -> Path:
    blob = torch.load(path, weights_only=True)
    edit(blob)
    out = path.with_name("tampered.pt")
    torch.save(blob, out)
    return out


def test_incompatible_checkpoints(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(path, _model(), train=TINY.train)
    with pytest.raises(ValueError, match="format version 99"):
        load_checkpoint(_tamper(path, lambda b: b.update(version=99)))

    def flip(b: dict[str, Any]) -> None:
        b["state_dict"]["feat_mean"][0] += 1.0

    with pytest.raises(ValueError, match="sha256"):
        load_checkpoint(_tamper(path, flip))

    def wider(b: dict[str, Any]) -> None:  # a config that no longer fits the weights
        b["config"]["model"]["denoiser"]["d_model"] = 64

    with pytest.raises(ValueError, match="has shape"):
        load_checkpoint(_tamper(path, wider))

    def bad_key(b: dict[str, Any]) -> None:
        b["config"]["model"]["denoiser"]["width"] = 3

    with pytest.raises(ValueError, match=r"bad config: config\.model\.denoiser: unknown key"):
        load_checkpoint(_tamper(path, bad_key))

    def ablated(b: dict[str, Any]) -> None:  # the scene encoder's weights no longer expected
        b["config"]["model"]["use_scene"] = False

    with pytest.raises(ValueError, match="unexpected"):
        load_checkpoint(_tamper(path, ablated))


def _version_1(run: RunConfig) -> dict[str, Any]:
    """The run config as a version 1 file held it: one flat config, the sampling settings in
    the model's sections and the removed experiments off."""
    data = run.to_dict()
    flat, sp = data["model"], data["sampler"]
    flat.update(
        stride=sp["stride"], remove_yaw=False, use_prior=sp["use_prior"],
        align_hands=sp["align_hands"], align_feet=sp["align_feet"], guidance=sp["guidance"],
        train=data["train"],
    )  # fmt: skip
    flat["prior"]["temperature"] = sp["temperature"]
    flat["scene"].update(cache_region=sp["cache_region"], floor_anchor=sp["floor_anchor"])
    flat["diffusion"].update(
        steps=sp["steps"], t_start=sp["t_start"], noise_init=sp["noise_init"],
        fusion_sigma=0.0, standardize=False,
    )  # fmt: skip
    return flat


def test_version_1_files_are_migrated_on_load(tmp_path: Path) -> None:
    model = _model()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, train=TINY.train)

    def old(b: dict[str, Any]) -> None:
        b.update(version=1, config=_version_1(TINY))

    loaded, meta = load_checkpoint(_tamper(path, old))
    assert meta["version"] == 1 and meta["config"] == TINY.to_dict()
    assert run_config(meta) == TINY and loaded.sampling == TINY.sampler
    batch = random_batch(model.cfg, b=1)
    outs = [
        m.sample(batch.features, batch.scene_points, generator=torch.Generator().manual_seed(1))
        for m in (model, loaded)
    ]
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)

    def fused(b: dict[str, Any]) -> None:  # a sampling-only experiment: dropped
        old(b)
        b["config"]["diffusion"]["fusion_sigma"] = 0.09

    assert run_config(load_checkpoint(_tamper(path, fused))[1]) == TINY

    def yaw(b: dict[str, Any]) -> None:  # weights trained in another frame: refused
        old(b)
        b["config"]["remove_yaw"] = True

    with pytest.raises(ValueError, match="bad config: remove_yaw is on"):
        load_checkpoint(_tamper(path, yaw))

    def standardized(b: dict[str, Any]) -> None:
        old(b)
        b["config"]["diffusion"]["standardize"] = True

    with pytest.raises(ValueError, match=r"bad config: diffusion\.standardize is on"):
        load_checkpoint(_tamper(path, standardized))
