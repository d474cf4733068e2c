"""Version-1 checkpoints (one flat config, written before the config split) load as run configs:
the shipped files sample as before, and a run saved mid-way by the old code resumes to the very
weights the old code reached."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from model.checkpoint import VERSION, load_checkpoint, migrate_config, run_config, save_checkpoint
from model.config import GuidanceConfig, SamplerConfig, get_config
from model.dataset import WindowDataset
from model.train import LoopSettings, TrainState, train
from tests.model.model_helpers import two_walk_windows

REPO = Path(__file__).resolve().parents[2]
CHECKPOINTS = REPO / "checkpoints"
# A tiny run (train.prior_input 0.5, cold_start 0.5) the old code saved after pae 2, prior 2 and
# denoiser 2 steps, and the weights hash its own resume to denoiser step 4 reached.
V1_RUN = Path(__file__).parent / "fixtures" / "v1_run"
V1_SHA_AFTER_4 = "03c13d227d09e14c134b40b33751e03dd277e075a05376f45c68a42c32fdbb99"
QUIET = LoopSettings(log_every=1, val_every=2, val_batches=1, ckpt_every=2, warmup=1)


def _version(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=True)["version"])


def test_the_shipped_model_keeps_its_sampling_and_weights() -> None:
    path = CHECKPOINTS / "s2fusion.pt"
    assert _version(path) == 1  # the file on disk is the old format
    model, meta = load_checkpoint(path)
    assert model.sampling == SamplerConfig(
        stride=10,
        steps=1,
        t_start=40,
        noise_init=False,
        temperature=0.0,
        guidance=GuidanceConfig(phase=False),
    )
    run = run_config(meta)
    assert run.model == model.cfg and run.model.name == "realtime"
    assert run.train.prior_input == 0.5 and run.train.cooldown == 600
    assert meta["sha256"].startswith("9cd46e186397")


@pytest.mark.parametrize(
    "name", ["s2fusion", "baseline", "ablations/full-200", "ablations/no-scene-200",
             "ablations/no-pae-200"],
)  # fmt: skip
def test_every_shipped_file_loads(name: str) -> None:
    model, meta = load_checkpoint(CHECKPOINTS / f"{name}.pt")
    assert run_config(meta).model == model.cfg


def test_removed_experiments_are_refused_or_dropped() -> None:
    old = torch.load(CHECKPOINTS / "ablations" / "full-200.pt", weights_only=True)["config"]
    assert old["diffusion"]["fusion_sigma"] == 0.09
    migrated = migrate_config(old)
    assert "fusion_sigma" not in migrated["model"]["diffusion"]
    assert migrated["sampler"]["guidance"]["phase"] is True
    for key, section in (("remove_yaw", None), ("standardize", "diffusion")):
        bad = {**old, section: {**old[section], key: True}} if section else {**old, key: True}
        with pytest.raises(ValueError, match=key):
            migrate_config(bad)


def test_a_saved_file_is_the_new_version_and_round_trips(tmp_path: Path) -> None:
    model, meta = load_checkpoint(CHECKPOINTS / "s2fusion.pt")
    run = run_config(meta)
    save_checkpoint(tmp_path / "m.pt", model, meta=meta["meta"], train=run.train)
    assert _version(tmp_path / "m.pt") == VERSION == 2
    again, meta2 = load_checkpoint(tmp_path / "m.pt")
    assert run_config(meta2) == run and again.sampling == model.sampling
    assert meta2["sha256"] == meta["sha256"]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> WindowDataset:
    return two_walk_windows(tmp_path_factory)


def test_a_run_the_old_code_saved_mid_way_resumes_exactly(
    data: WindowDataset, tmp_path: Path
) -> None:
    state = TrainState.from_dict(torch.load(V1_RUN / "s2fusion.state.pt", weights_only=True))
    assert state.done == ["pae", "prior", "denoiser"] and state.steps["denoiser"] == 2
    assert set(state.optim) == {"pae", "prior", "denoiser"}
    run = tmp_path / "run"
    shutil.copytree(V1_RUN, run)
    fresh = get_config("tiny")  # the checkpoint's own config wins on resume
    train("denoiser", data, fresh, run, steps=4, loop=QUIET, log=lambda m: None, resume=True)
    _, meta = load_checkpoint(run / "s2fusion.pt")
    assert meta["meta"]["steps"] == {"pae": 2, "prior": 2, "denoiser": 4}
    assert meta["sha256"] == V1_SHA_AFTER_4
    assert run_config(meta).train.prior_input == 0.5 and _version(run / "s2fusion.pt") == 2
