"""`evaluate`: metrics JSON layout, predictions npz, modes, world offset, scene files, errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.baseline import Baseline
from model.checkpoint import load_checkpoint, save_checkpoint
from model.config import get_config, setting_keys
from model.data.readers import read_mocap
from model.data.retarget import retarget
from model.evaluate import (
    _sdf,
    clip_scene,
    evaluate,
    evaluate_clips,
    evaluate_file,
    format_table,
    load_ground_truth,
    write_outputs,
)
from model.metrics import PENETRATION_MARGIN_M
from model.s2fusion import S2Fusion
from model.scene import load_scene
from service.cli import evaluate as cli_evaluate
from service.cli import main
from tests.model.model_helpers import one_thread  # noqa: F401

ASSETS = Path(__file__).resolve().parents[2] / "assets"
CLIP = ASSETS / "cmu" / "02_01.amc.gz"
SHIPPED = ASSETS.parent / "checkpoints"
TINY = get_config("tiny")


@pytest.fixture(scope="module")
def model() -> S2Fusion:
    torch.manual_seed(0)
    return S2Fusion(TINY.model, TINY.sampler).eval()


@pytest.fixture(scope="module")
def checkpoint(model: S2Fusion, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "s2fusion.pt"
    save_checkpoint(path, model, train=TINY.train)
    return path


@pytest.mark.slow
def test_ground_truth_is_the_retargeted_clip(model: S2Fusion) -> None:
    # Without the foot alignment, which lifts the whole body when a random-weight pose puts a
    # hip under the floor (the legs cannot reach above it).
    plain = S2Fusion(model.cfg, dataclasses.replace(model.sampling, align_feet=False))
    plain.load_state_dict(model.state_dict())
    res = evaluate_file(plain.eval(), CLIP)
    _, joints = retarget(read_mocap(CLIP)).fk()
    assert np.allclose(res.gt_joints, joints, atol=1e-5)
    assert res.pred_joints.shape == res.gt_joints.shape == (len(joints), 22, 3)
    # The sampler places the root by the tracked head: predicted and true heads coincide.
    assert np.allclose(res.pred_joints[:, 15], res.gt_joints[:, 15], atol=1e-4)
    assert res.metrics["gt_penetration_pct"] == 0.0  # the synthesized scene is clear of the body


@pytest.mark.slow
def test_world_offset_moves_motion_and_scene(model: S2Fusion) -> None:
    base = evaluate_file(model, CLIP, seed=3, mode="offline")
    up = evaluate_file(model, CLIP, seed=3, mode="offline", world_offset=0.3)
    assert np.allclose(up.gt_joints[..., 1], base.gt_joints[..., 1] + 0.3, atol=1e-5)
    assert np.allclose(up.gt_joints[..., [0, 2]], base.gt_joints[..., [0, 2]], atol=1e-6)
    assert up.metrics["gt_penetration_pct"] == 0.0  # the floor rose with the body
    assert up.metrics["gt_fs_mm"] == pytest.approx(base.metrics["gt_fs_mm"], rel=1e-4)


def test_modes_and_report_layout(model: S2Fusion, tmp_path: Path) -> None:
    report, results = evaluate(model, [CLIP, CLIP.parent], mode="offline", log=lambda m: None)
    assert len(results) == 1  # the folder holds the same file once: no duplicates
    overall, per_file = report["overall"], report["per_file"]
    assert isinstance(overall, dict) and isinstance(per_file, dict)
    assert set(per_file) == {"02_01.amc.gz"}
    assert all(k.endswith(("_deg", "_mm", "_mm_s", "_m_s3", "_pct")) for k in overall)
    assert "mpjpe_mm" in format_table(report) and "overall" in format_table(report)
    out, preds = tmp_path / "m.json", tmp_path / "p.npz"
    write_outputs(report, results, out, preds)
    assert json.loads(out.read_text())["settings"]["mode"] == "offline"
    with np.load(preds) as z:
        assert set(z.files) == {
            "pred_joints", "gt_joints", "pred_rot6d", "gt_rot6d", "file_id", "file_names", "fps",
        }  # fmt: skip
        assert z["file_id"].shape == (len(results[0].gt_joints),)
    with pytest.raises(ValueError, match="unknown mode"):
        evaluate(model, [CLIP], mode="batch")  # type: ignore[arg-type]


def test_scene_file_and_baseline(tmp_path: Path) -> None:
    room = load_scene(ASSETS / "habitat" / "simple_room.glb", up_axis="z", n_points=20_000)
    torch.manual_seed(0)
    base = Baseline(TINY.model, TINY.sampler).eval()
    res = evaluate_file(base, CLIP, scene=room)
    assert np.isfinite(res.metrics["mpjpe_mm"]) and "penetration_pct" in res.metrics


def test_the_baseline_stands_on_the_clips_floor_wherever_it_is() -> None:
    """Feet are aligned to the clip's scene for every model, not to y = 0 (the CMU clip's floor
    is not at 0, and the lifted one 0.3 m above it): the shipped baseline's published feet stay
    out of the floor. (Aligned to y = 0 they were under it in 100 % and 58 % of the frames.)"""
    base, _ = load_checkpoint(SHIPPED / "baseline.pt")
    assert base.sampling.align_feet
    for offset in (0.0, 0.3):
        res = evaluate_file(base, CLIP, seed=1, mode="streaming", world_offset=offset)
        assert res.metrics["gt_penetration_pct"] == 0.0
        assert res.metrics["penetration_pct"] == 0.0, offset


def test_cli_end_to_end(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, preds = tmp_path / "metrics.json", tmp_path / "preds.npz"
    argv = ["evaluate", "--data", str(CLIP), "--checkpoint", str(checkpoint), "--out", str(out)]
    extra = ["--save-predictions", str(preds), "--world-offset", "0.3", "--mode", "offline"]
    assert main([*argv, *extra]) == 0
    assert "overall" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["settings"]["world_offset_m"] == 0.3
    assert report["checkpoint"] == str(checkpoint)
    with np.load(preds) as z:
        assert z["pred_rot6d"].shape[1:] == (22, 6)


def test_cli_errors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli_evaluate, "DEFAULT_CHECKPOINT", tmp_path / "none.pt")
    assert main(["evaluate", "--data", str(CLIP), "--out", str(tmp_path / "m.json")]) == 2
    assert "no shipped checkpoint" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    argv = ["evaluate", "--data", str(CLIP), "--checkpoint", str(bad), "--out", str(tmp_path / "m")]
    assert main(argv) == 2
    assert "bad.pt" in capsys.readouterr().err


def test_split_val_maps_clip_names_to_files(
    model: S2Fusion, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--split val` evaluates exactly the checkpoint's data.val_clips (dataset naming: the file
    name up to its first dot), with --set / --stride / --no-guidance recorded in the JSON."""
    ckpt = tmp_path / "s2fusion.pt"
    save_checkpoint(ckpt, model, data={"val_clips": ["02_01"]}, train=TINY.train)
    out = tmp_path / "val.json"
    argv = ["evaluate", "--split", "val", "--checkpoint", str(ckpt), "--out", str(out)]
    extra = ["--data", str(CLIP.parent), "--set", "use_prior=false", "--stride", "16"]
    assert main([*argv, *extra, "--no-guidance", "--steps", "1"]) == 0
    assert "found all 1 validation clips" in capsys.readouterr().out
    report = json.loads(out.read_text())
    assert report["split"] == "val" and list(report["per_file"]) == ["02_01.amc.gz"]
    settings = report["settings"]
    assert settings["stride"] == 16 and settings["steps"] == 1 and settings["guidance"] is False
    assert settings["use_prior"] is False and settings["overrides"] == {"use_prior": False}
    assert len(report["per_joint_mpjpe_mm"]) == 22

    save_checkpoint(
        ckpt, model, data={"val_clips": ["02_01", "dataset-1_bow_active_001"]}, train=TINY.train
    )
    assert main([*argv, *extra]) == 2
    err = capsys.readouterr().err
    assert "1 of the 2 validation clips are not under" in err and "dataset-1_bow" in err
    save_checkpoint(ckpt, model, train=TINY.train)
    assert main([*argv, *extra]) == 2
    assert "records no data.val_clips" in capsys.readouterr().err


def test_cli_refuses_unknown_override(
    checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", "--data", str(CLIP), "--checkpoint", str(checkpoint)]
    assert main([*argv, "--out", str(tmp_path / "m.json"), "--set", "window=8"]) == 2
    err = capsys.readouterr().err
    assert "override 'window': no setting 'window'" in err
    # It names the sampler's settings (those of the CLI's help that are not in a section).
    here = [k for k in cli_evaluate.SET_KEYS.split(", ") if "." not in k]
    assert all(k in err for k in here) and "guidance.…" in err
    assert here == [k for k in setting_keys(TINY.sampler) if "." not in k]


def test_penetration_sdf_prefilter_matches_the_exact_distance() -> None:
    """The bounding-box shortcut of the metric's signed distance decides 'deeper than the
    margin inside' exactly as the full computation does, on points around a synthesized room."""
    gt = load_ground_truth(CLIP, 30.0)
    scene = clip_scene(gt)
    rng = np.random.default_rng(0)
    lo, hi = scene.mesh.bounds
    q = rng.uniform(lo - 0.2, hi + 0.2, size=(3000, 3))
    fast = _sdf(scene)
    assert fast is not None
    exact = scene.signed_distance(q)
    got = fast(q)
    assert 20 < (exact > PENETRATION_MARGIN_M).sum() < 2980  # both kinds of points are present
    assert np.array_equal(got > PENETRATION_MARGIN_M, exact > PENETRATION_MARGIN_M)
    assert np.allclose(got[got != 0], exact[got != 0])


def test_kept_clip_scenes_give_the_same_results(model: S2Fusion) -> None:
    """A caller's scenes kept at offset 0 and moved per run equal scenes made for the run."""
    gt = load_ground_truth(CLIP, 30.0)
    kept = [clip_scene(gt, None, 0.0, 2)]
    for offset in (0.0, 0.3):
        made = evaluate_clips(model, [gt], mode="offline", world_offset=offset, seed=2)[0]
        reused = evaluate_clips(
            model, [gt], mode="offline", world_offset=offset, seed=2, clip_scenes=kept
        )[0]
        assert made.metrics == reused.metrics
    assert kept[0].floor_height == clip_scene(gt, None, 0.0, 2).floor_height  # not moved in place
    with pytest.raises(ValueError, match="2 clip scenes for 1 clips"):
        evaluate_clips(model, [gt], clip_scenes=kept * 2)
