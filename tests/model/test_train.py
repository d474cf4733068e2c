"""The training loop (tiny config): checkpoints, history, validation, exact resume; and the
end-to-end smoke test of `s2stream train` + `s2stream evaluate` on the bundled CMU walk."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from model.augment import Augmentation
from model.batch import Batch
from model.checkpoint import load_checkpoint, run_config
from model.config import get_config, with_overrides
from model.dataset import WindowDataset
from model.s2fusion import S2Fusion
from model.train import LoopSettings, Part, TrainState, lr_factor, parts_of, train
from service.cli import main
from tests.model.model_helpers import two_walk_windows

CMU = Path(__file__).resolve().parents[2] / "assets" / "cmu"
QUIET = LoopSettings(log_every=1, val_every=2, val_batches=1, ckpt_every=2, warmup=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> WindowDataset:
    return two_walk_windows(tmp_path_factory)


def _history(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]


def test_train_pae_writes_checkpoint_history_and_validation(
    data: WindowDataset, tmp_path: Path
) -> None:
    logs: list[str] = []
    res = train("pae", data, get_config("tiny"), tmp_path, steps=3, loop=QUIET, log=logs.append)
    assert res.steps == {"pae": 3}
    model, meta = load_checkpoint(tmp_path / "s2fusion.pt")
    assert meta["meta"]["done"] == ["pae"] and meta["data"]["val_windows"] > 0
    rows = _history(tmp_path)
    assert [r["step"] for r in rows if r["split"] == "train"] == [1, 2, 3]
    assert [r["step"] for r in rows if r["split"] == "val"] == [2, 3]
    assert all(np.isfinite(r["loss"]) for r in rows)
    assert any("steps/s" in m and "ETA" in m for m in logs)
    # Feature standardisation was set from the data (not left at 0/1).
    assert not torch.allclose(model.feat_std, torch.ones_like(model.feat_std))
    with pytest.raises(ValueError, match="exists: pass resume"):
        train("pae", data, get_config("tiny"), tmp_path, steps=3, loop=QUIET, log=logs.append)


@pytest.mark.slow
def test_resume_continues_exactly(data: WindowDataset, tmp_path: Path) -> None:
    cfg = get_config("tiny")
    straight, split = tmp_path / "straight", tmp_path / "split"
    # The straight run prefetches its batches in threads; the split one builds them inline.
    threaded = LoopSettings(log_every=1, val_every=2, val_batches=1, warmup=1, data_threads=2)
    train("prior", data, cfg, straight, steps=4, loop=threaded, log=lambda m: None)
    train("prior", data, cfg, split, steps=2, loop=QUIET, log=lambda m: None)
    logs: list[str] = []
    train("prior", data, cfg, split, steps=4, resume=True, loop=QUIET, log=logs.append)
    assert any("resuming at step 2/4" in m for m in logs)
    a, _ = load_checkpoint(straight / "s2fusion.pt")
    b, _ = load_checkpoint(split / "s2fusion.pt")
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.allclose(pa, pb, atol=1e-6), name
    # Already trained to 4 steps: asking again for 4 skips.
    logs.clear()
    train("prior", data, cfg, split, steps=4, resume=True, loop=QUIET, log=logs.append)
    assert any("already trained" in m for m in logs)


def test_parts_of() -> None:
    assert parts_of("all") == ("pae", "prior", "denoiser", "baseline")
    assert parts_of("denoiser") == ("denoiser",)
    with pytest.raises(ValueError, match="unknown part"):
        parts_of("vae")  # type: ignore[arg-type]


def test_cli_rejects_bad_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "pae", "--data", str(CMU), "--config", "tiny", "--out", str(tmp_path)]
    assert main([*argv, "--steps", "0"]) == 2
    assert "--steps must be positive" in capsys.readouterr().err
    assert main([*argv, "--config", "huge"]) == 2
    assert "unknown config" in capsys.readouterr().err


@pytest.mark.slow
def test_smoke_train_every_part_then_evaluate(tmp_path: Path) -> None:
    """s2stream train all (tiny, 2 steps per part) on the bundled walk, then evaluate it."""
    out = tmp_path / "run"
    clip, asf = CMU / "02_01.amc.gz", CMU / "02.asf"
    train_args = ["train", "all", "--data", str(clip), "--asf", str(asf), "--config", "tiny"]
    assert main([*train_args, "--out", str(out), "--steps", "2", "--val-fraction", "0"]) == 0
    for kind in ("s2fusion", "baseline"):
        _, meta = load_checkpoint(out / f"{kind}.pt")
        assert meta["config"]["model"]["name"] == "tiny"
    _, meta = load_checkpoint(out / "s2fusion.pt")
    assert meta["meta"]["done"] == ["pae", "prior", "denoiser"]
    parts = {r["part"] for r in _history(out)}
    assert parts == {"pae", "prior", "denoiser", "baseline"}

    metrics, preds = tmp_path / "metrics.json", tmp_path / "preds.npz"
    eval_args = ["evaluate", "--data", str(clip), "--asf", str(asf), "--out", str(metrics)]
    ckpt = ["--checkpoint", str(out / "s2fusion.pt"), "--save-predictions", str(preds)]
    assert main([*eval_args, *ckpt]) == 0
    report = json.loads(metrics.read_text())
    for key in ("mpjre_deg", "mpjpe_mm", "mpjve_mm_s", "jitter_m_s3", "fs_mm", "hand_pe_mm",
                "upper_pe_mm", "lower_pe_mm", "penetration_pct", "seam_jump_mm"):  # fmt: skip
        assert np.isfinite(report["overall"][key]), key
        assert np.isfinite(report["per_file"]["02_01.amc.gz"][key]), key
    with np.load(preds) as z:
        t = len(z["file_id"])
        assert 80 <= t <= 90
        assert z["pred_joints"].shape == z["gt_joints"].shape == (t, 22, 3)
        assert z["pred_rot6d"].shape == z["gt_rot6d"].shape == (t, 22, 6)
        assert z["file_names"].tolist() == ["02_01.amc.gz"] and float(z["fps"]) == 30.0
        assert np.isfinite(z["pred_joints"]).all()


def test_init_from_copies_pae_and_prior_for_an_ablation(
    data: WindowDataset, tmp_path: Path
) -> None:
    full, ablation = tmp_path / "full", tmp_path / "no-scene"
    cfg = get_config("tiny")
    train("pae", data, cfg, full, steps=2, loop=QUIET, log=lambda m: None)
    train("prior", data, cfg, full, steps=2, loop=QUIET, log=lambda m: None, resume=True)
    src, _ = load_checkpoint(full / "s2fusion.pt")
    no_scene = with_overrides(cfg, ["model.use_scene=false", "model.name=tiny-no-scene"])
    logs: list[str] = []
    train(
        "denoiser", data, no_scene, ablation, steps=2, loop=QUIET, log=logs.append,
        init_from=full / "s2fusion.pt",
    )  # fmt: skip
    model, meta = load_checkpoint(ablation / "s2fusion.pt")
    assert model.cfg.use_scene is False and model.scene_encoder is None
    assert meta["meta"]["done"] == ["pae", "prior", "denoiser"]
    assert meta["meta"]["steps"] == {"pae": 2, "prior": 2, "denoiser": 2}
    assert meta["meta"]["init_from"]["parts"] == ["pae", "prior"]
    for part in ("pae", "prior"):
        for k, v in getattr(src, part).state_dict().items():
            assert torch.equal(getattr(model, part).state_dict()[k], v), (part, k)
    assert torch.equal(model.feat_std, src.feat_std)
    assert any("copied from" in m for m in logs)
    # A part trained with other conditioning does not fit: a clear error, not a silent copy.
    no_pae = with_overrides(cfg, ["model.use_pae=false"])
    with pytest.raises(ValueError, match="does not fit this config"):
        train(
            "denoiser", data, no_pae, tmp_path / "bad", steps=1, loop=QUIET, log=lambda m: None,
            init_from=full / "s2fusion.pt",
        )  # fmt: skip


def test_training_batches_take_the_cold_start_fraction_and_validation_does_not(
    data: WindowDataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[tuple[str, float]] = []
    real = WindowDataset.sample

    def sample(self: WindowDataset, split: str, *args: Any, **kwargs: Any) -> Batch:
        seen.append((split, float(kwargs.get("cold_start", 0.0))))
        return real(self, split, *args, **kwargs)

    monkeypatch.setattr(WindowDataset, "sample", sample)
    cfg = with_overrides(get_config("tiny"), ["train.cold_start=0.5"])
    train("baseline", data, cfg, tmp_path, steps=2, loop=QUIET, log=lambda m: None)
    assert seen.count(("train", 0.5)) == 2  # one batch per step (feature stats draw plain ones)
    assert {c for split, c in seen if split == "val"} == {0.0}


def test_a_resumed_run_takes_train_and_sampler_overrides_over_its_checkpoints_config(
    data: WindowDataset, tmp_path: Path
) -> None:
    cfg = get_config("tiny")
    train("pae", data, cfg, tmp_path, steps=1, loop=QUIET, log=lambda m: None)
    logs: list[str] = []
    other = with_overrides(cfg, ["train.lr=0.5"])  # the checkpoint's config wins over it
    train(
        "pae", data, other, tmp_path, steps=2, loop=QUIET, log=logs.append, resume=True,
        overrides=["train.cooldown=4", "sampler.stride=2"],
    )  # fmt: skip
    assert any("resuming with the checkpoint's config 'tiny'" in m for m in logs)
    model, meta = load_checkpoint(tmp_path / "s2fusion.pt")
    run = run_config(meta)
    assert run.train.cooldown == 4 and run.train.lr == cfg.train.lr
    assert run.sampler.stride == 2 and model.sampling.stride == 2 and run.model == cfg.model
    # Step 2 of 2 ran at the checkpoint's lr under the new cool-down: lr * (2 - 2 + 1) / 4.
    assert _lr(tmp_path, "s2fusion", "pae") == pytest.approx(cfg.train.lr / 4)
    with pytest.raises(ValueError, match="a resumed run keeps its architecture"):
        train(
            "pae", data, cfg, tmp_path, steps=3, loop=QUIET, log=lambda m: None, resume=True,
            overrides=["model.use_scene=false"],
        )  # fmt: skip


def test_the_training_state_reads_the_state_files_of_before() -> None:
    # A state written with the removed warm start: its record is dropped, the rest kept.
    old = {"done": ["pae"], "steps": {"pae": 3}, "optim": {}, "denoiser_from": {"steps": 2}}
    state = TrainState.from_dict(old)
    assert state.to_dict() == {"done": ["pae"], "steps": {"pae": 3}, "optim": {}}
    assert state.base("prior") == 0
    state.init_from = {"file": "src.pt", "parts": ["prior"], "steps": {"prior": 5}}
    assert state.base("prior") == 5 and TrainState.from_dict(state.to_dict()) == state


def test_lr_factor_warms_up_holds_then_cools_down_to_one_over_cooldown() -> None:
    assert [lr_factor(s, 10, 2, 0) for s in (1, 2, 10)] == [0.5, 1.0, 1.0]
    assert [lr_factor(s, 10, 1, 4) for s in range(6, 11)] == [1.0, 1.0, 0.75, 0.5, 0.25]
    # A resumed run with more steps moves the cool-down to its new end.
    assert lr_factor(10, 20, 1, 4) == 1.0


def test_the_loop_runs_the_cooldown_schedule(data: WindowDataset, tmp_path: Path) -> None:
    cfg = with_overrides(get_config("tiny"), ["train.cooldown=4", "train.lr=0.01"])
    train("baseline", data, cfg, tmp_path, steps=3, loop=QUIET, log=lambda m: None)
    state = torch.load(tmp_path / "baseline.state.pt", weights_only=False)
    # The last step ran at lr * (3 - 3 + 1) / 4.
    assert state["optim"]["baseline"]["param_groups"][0]["lr"] == pytest.approx(0.0025)


def test_snapshots_keep_the_weights_every_n_steps(data: WindowDataset, tmp_path: Path) -> None:
    loop = LoopSettings(log_every=1, val_every=2, val_batches=1, ckpt_every=2, snapshot_every=2)
    train("baseline", data, get_config("tiny"), tmp_path, steps=5, loop=loop, log=lambda m: None)
    names = sorted(p.name for p in (tmp_path / "snapshots").iterdir())
    assert names == ["baseline-baseline-2.pt", "baseline-baseline-4.pt"]
    snap, meta = load_checkpoint(tmp_path / "snapshots" / "baseline-baseline-4.pt")
    last, _ = load_checkpoint(tmp_path / "baseline.pt")
    assert meta["meta"]["steps"] == {"baseline": 4}
    # Step 4's weights, not the final ones.
    pairs = zip(snap.parameters(), last.parameters(), strict=True)
    assert not all(torch.equal(a, b) for a, b in pairs)


AUGMENTED = [
    "train.mirror=0.5", "train.body_scale_min=0.85", "train.body_scale_max=1.15",
    "train.speed_min=0.8", "train.speed_max=1.25", "train.tracker_pos_noise_m=0.005",
    "train.tracker_rot_noise_deg=2", "train.tracker_dropout=0.1",
]  # fmt: skip


def test_training_batches_take_the_augmentations_and_validation_does_not(
    data: WindowDataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[tuple[str, Augmentation | None]] = []
    real = WindowDataset.sample

    def sample(self: WindowDataset, split: str, *args: Any, **kwargs: Any) -> Batch:
        seen.append((split, kwargs.get("augmentation")))
        return real(self, split, *args, **kwargs)

    monkeypatch.setattr(WindowDataset, "sample", sample)
    cfg = with_overrides(get_config("tiny"), AUGMENTED)
    train("baseline", data, cfg, tmp_path, steps=2, loop=QUIET, log=lambda m: None)
    expected = Augmentation.from_train(cfg.train)
    assert expected.active and seen.count(("train", expected)) == 2
    assert {a for split, a in seen if split == "val"} == {None}


def _lr(out: Path, kind: str, part: str) -> float:
    state = torch.load(out / f"{kind}.state.pt", weights_only=False)
    return float(state["optim"][part]["param_groups"][0]["lr"])


def test_fine_tuning_every_part_from_a_checkpoint_trains_steps_more(
    data: WindowDataset, tmp_path: Path
) -> None:
    src, out = tmp_path / "src", tmp_path / "ft"
    cfg = get_config("tiny")
    parts: tuple[Part, ...] = ("pae", "prior", "denoiser")
    for i, part in enumerate(parts):
        train(part, data, cfg, src, steps=2, loop=QUIET, log=lambda m: None, resume=i > 0)
    source, _ = load_checkpoint(src / "s2fusion.pt")
    ft = with_overrides(cfg, AUGMENTED)
    loop = LoopSettings(log_every=1, val_every=2, val_batches=1, ckpt_every=2, warmup=4)
    logs: list[str] = []
    train(
        "denoiser", data, ft, out, steps=2, loop=loop, log=logs.append,
        init_from=src / "s2fusion.pt", init_parts=("pae", "prior", "denoiser"),
    )  # fmt: skip
    model, meta = load_checkpoint(out / "s2fusion.pt")
    assert isinstance(model, S2Fusion) and isinstance(source, S2Fusion)
    assert meta["meta"]["steps"] == {"pae": 2, "prior": 2, "denoiser": 4}
    assert meta["meta"]["init_from"]["steps"] == {"pae": 2, "prior": 2, "denoiser": 2}
    assert run_config(meta).train.mirror == 0.5
    assert any("fine-tuning from the copied 2 steps: 2 more" in m for m in logs)
    assert [r["step"] for r in _history(out) if r["split"] == "train"] == [3, 4]
    assert all(np.isfinite(r["loss"]) for r in _history(out))
    for part in ("pae", "prior"):  # copied, not trained by this call
        for k, v in getattr(source, part).state_dict().items():
            assert torch.equal(getattr(model, part).state_dict()[k], v), (part, k)
    assert model.scene_encoder is not None and source.scene_encoder is not None
    moved = zip(model.denoiser.parameters(), source.denoiser.parameters(), strict=True)
    assert not all(torch.equal(a, b) for a, b in moved)  # the denoiser trained on
    # A fresh optimizer whose warm-up starts at the fine-tuning's first step: 2 of 4.
    assert _lr(out, "s2fusion", "denoiser") == pytest.approx(cfg.train.lr * 2 / 4)
    # Resumed, --steps still counts from the copied steps; another copied part fine-tunes too.
    logs.clear()
    train("denoiser", data, ft, out, steps=3, loop=loop, log=logs.append, resume=True)
    assert any("resuming at step 4/5" in m for m in logs)
    train("pae", data, ft, out, steps=1, loop=loop, log=lambda m: None, resume=True)
    _, meta = load_checkpoint(out / "s2fusion.pt")
    assert meta["meta"]["steps"] == {"pae": 3, "prior": 2, "denoiser": 5}
    # "all" keeps the copied parts as they are (an ablation's reuse) and trains the others.
    res = train(
        "all", data, cfg, tmp_path / "all", steps=1, loop=QUIET, log=lambda m: None,
        init_from=src / "s2fusion.pt",
    )  # fmt: skip
    assert res.steps == {"pae": 2, "prior": 2, "denoiser": 1, "baseline": 1}
    kept, _ = load_checkpoint(tmp_path / "all" / "s2fusion.pt")
    for k, v in source.prior.state_dict().items():
        assert torch.equal(kept.prior.state_dict()[k], v), k


def test_fine_tuning_the_baseline_starts_from_its_weights(
    data: WindowDataset, tmp_path: Path
) -> None:
    src = tmp_path / "src"
    train("baseline", data, get_config("tiny"), src, steps=2, loop=QUIET, log=lambda m: None)
    source, _ = load_checkpoint(src / "baseline.pt")
    # lr 0: the weights stay as copied, so the copy itself is checked.
    frozen = with_overrides(get_config("tiny"), ["train.lr=0.0"])
    kw: dict[str, Any] = dict(
        steps=2, loop=QUIET, log=lambda m: None, init_from=src / "baseline.pt"
    )
    train("baseline", data, frozen, tmp_path / "copy", **kw)
    copy, meta = load_checkpoint(tmp_path / "copy" / "baseline.pt")
    assert meta["meta"]["steps"] == {"baseline": 4} and meta["meta"]["done"] == ["baseline"]
    for (name, a), b in zip(copy.state_dict().items(), source.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    train("baseline", data, with_overrides(get_config("tiny"), AUGMENTED), tmp_path / "ft", **kw)
    tuned, _ = load_checkpoint(tmp_path / "ft" / "baseline.pt")
    pairs = zip(tuned.parameters(), source.parameters(), strict=True)
    assert not all(torch.equal(a, b) for a, b in pairs)
    # The source must be of the model's kind.
    with pytest.raises(ValueError, match="not an S²Fusion checkpoint"):
        train("pae", data, get_config("tiny"), tmp_path / "bad", **kw)


def test_cli_fine_tunes_from_a_checkpoint_with_augmentation_settings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    clip, asf = CMU / "02_01.amc.gz", CMU / "02.asf"
    common = ["--data", str(clip), "--asf", str(asf), "--steps", "1", "--val-fraction", "0"]
    src, ft = tmp_path / "src", tmp_path / "ft"
    argv = ["train", "baseline", *common, "--config", "tiny", "--out", str(src)]
    sets = ["--set", "train.mirror=0.5", "--set", "train.speed_max=1.25"]
    assert main([*argv, *sets, "--cache", str(tmp_path / "cache")]) == 0
    _, meta = load_checkpoint(src / "baseline.pt")
    assert meta["config"]["train"]["mirror"] == 0.5 and meta["config"]["train"]["speed_max"] == 1.25
    ckpt = str(src / "baseline.pt")
    # As the fine-tuning recipe runs it: --resume from the first call, on an empty folder.
    tune = ["train", "baseline", *common, "--init-from", ckpt, "--out", str(ft), "--resume"]
    extra = ["--set", "train.tracker_dropout=0.1", "--cache", str(tmp_path / "cache")]
    assert main([*tune, "--config", ckpt, *extra]) == 0
    _, meta = load_checkpoint(ft / "baseline.pt")
    assert meta["meta"]["steps"] == {"baseline": 2}
    assert meta["config"]["model"]["name"] == "tiny" and meta["config"]["train"]["mirror"] == 0.5
    assert meta["config"]["train"]["tracker_dropout"] == 0.1
    capsys.readouterr()
    assert main([*tune, "--config", ckpt, *extra]) == 0  # run again: nothing left to do
    assert "already trained (2 >= 2 steps)" in capsys.readouterr().err
    assert main([*argv, "--set", "train.mirror=2"]) == 2
    assert "train.mirror must be in [0, 1]" in capsys.readouterr().err
    assert main([*argv, "--set", "train.body_scale_min=1.2"]) == 2
    assert "body_scale_min/max" in capsys.readouterr().err
    assert main([*tune, "--config", str(tmp_path / "none.pt")]) == 2
    assert "--config: no checkpoint" in capsys.readouterr().err
