"""bench/eval_report.py --quick end to end on tiny checkpoints and a short CMU clip: run files,
report.json / report.md / PNGs, missing checkpoints skipped, and a rerun skips finished runs."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import pytest
import torch

from bench import eval_report
from model.baseline import Baseline
from model.checkpoint import save_checkpoint
from model.config import tiny
from model.s2fusion import S2Fusion
from tests.model.model_helpers import one_thread  # noqa: F401

CMU = Path(__file__).resolve().parents[2] / "assets" / "cmu"


def _short_amc(src: Path, dst: Path, frames: int) -> None:
    """The clip's first `frames` AMC frames (120 fps): a frame starts with its number alone."""
    out = []
    with gzip.open(src, "rt") as f:
        for line in f:
            if line.strip().isdigit() and int(line) > frames:
                break
            out.append(line)
    with gzip.open(dst, "wt") as f:
        f.writelines(out)


@pytest.fixture(scope="module")
def layout(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("report")
    data = root / "cmu"
    data.mkdir()
    (data / "02.asf").write_bytes((CMU / "02.asf").read_bytes())
    _short_amc(CMU / "02_01.amc.gz", data / "02_01.amc.gz", 100)  # 25 frames at 30 Hz
    # A Bandai-like folder: labels.json indices into cfg/*_label.txt name the clip's label.
    bandai = root / "bandai"
    (bandai / "cfg").mkdir(parents=True)
    (bandai / "02.asf").write_bytes((CMU / "02.asf").read_bytes())
    _short_amc(CMU / "02_01.amc.gz", bandai / "02_01.amc.gz", 100)
    (bandai / "labels.json").write_text(json.dumps({"02_01": {"content": 1, "style": 0}}))
    (bandai / "cfg" / "content_label.txt").write_text("dataset-1_walk\ndataset-1_bow\n")
    (bandai / "cfg" / "style_label.txt").write_text("dataset-1_active\n")
    ckpts = root / "ckpts"
    (ckpts / "ablations").mkdir(parents=True)
    torch.manual_seed(0)
    data_info = {"val_clips": ["02_01"]}
    run = tiny()
    sp, tc = run.sampler, run.train
    save_checkpoint(ckpts / "s2fusion.pt", S2Fusion(run.model, sp), data=data_info, train=tc)
    save_checkpoint(ckpts / "baseline.pt", Baseline(run.model, sp), data=data_info, train=tc)
    save_checkpoint(ckpts / "ablations" / "full-200.pt", S2Fusion(run.model, sp), train=tc)
    no_scene = dataclasses.replace(run.model, use_scene=False)
    save_checkpoint(ckpts / "ablations" / "no-scene-200.pt", S2Fusion(no_scene, sp), train=tc)
    # no-pae-200.pt left out: its rows must be skipped with a warning.
    history = root / "history.jsonl"
    lines = [
        {"part": part, "step": step, "split": split, "loss": 1.0 / step}
        for part in ("pae", "prior")
        for step in (10, 20, 30)
        for split in ("train", "val")
    ]
    history.write_text("".join(json.dumps(p) + "\n" for p in lines))
    return {"root": root, "cmu": data, "bandai": bandai, "ckpts": ckpts, "history": history}


def test_quick_report_end_to_end_and_resume(
    layout: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = layout["root"] / "out"
    argv = [
        "--checkpoints", str(layout["ckpts"]), "--bandai", str(layout["bandai"]),
        "--cmu", str(layout["cmu"]), "--out", str(out), "--quick", "--quick-clips", "1",
        "--stride-ablations", "8", "--service-stride", "4", "--history", str(layout["history"]),
    ]  # fmt: skip
    assert eval_report.main(argv) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    # Every variant on both sets, the scene shifts on bandai only, none of no-pae-200.pt's.
    all_variants = eval_report.variants(eval_report.parse_args(argv))
    expected = {
        (v.name, s)
        for v in all_variants
        for s in ("bandai", "cmu")
        if s in v.sets and v.checkpoint != "ablations/no-pae-200.pt"
    }
    assert summary["runs_done"] == len(expected) and summary["runs_skipped"] == 0
    assert "no-pae-200.pt missing" in captured.err and "ETA" in captured.err
    runs = {p.stem for p in (out / "runs").glob("*.json")}
    assert runs == {f"{v}__{s}" for v, s in expected}

    report = json.loads((out / "report.json").read_text())
    assert set(report["sets"]) == {"bandai", "cmu"}
    row = report["sets"]["bandai"]["s2fusion-streaming"]
    assert row["settings"]["stride"] == 4 and row["settings"]["guidance"] is False
    assert report["sets"]["bandai"]["s2fusion-offline"]["settings"]["stride"] == 16
    assert report["sets"]["bandai"]["no-prior"]["settings"]["use_prior"] is False
    assert len(row["per_joint_mpjpe_mm"]) == 22
    shifts = {(r["model"], r["offset_m"]) for r in report["scene_shift"]}
    assert ("no-scene-200", -0.3) in shifts and ("full@stride8", 0.3) in shifts
    assert ("full@stride8-no-anchor", 0.3) in shifts
    bandai = report["sets"]["bandai"]
    assert bandai["full@stride8"]["settings"]["floor_anchor"] is True
    assert bandai["full@stride8-no-anchor_up0.3m"]["settings"]["floor_anchor"] is False
    assert bandai["full-200"]["settings"]["temperature"] == 0.0
    assert bandai["no-hand-alignment"]["settings"]["align_hands"] is False
    assert bandai["baseline-no-hand-alignment"]["settings"]["align_hands"] is False
    assert bandai["baseline@stride8"]["settings"]["align_hands"] is True
    worst = report["worst_clips"]["bandai"]
    assert worst[0]["clip"] == "02_01.amc.gz" and worst[0]["label"] == "bow / active"
    assert report["worst_clips"]["cmu"][0]["label"] == "cmu"
    md = (out / "report.md").read_text()
    assert "| s2fusion-streaming | 1 | 25 |" in md and "MPJPE (mm)" in md and "bow / active" in md
    for png in ("per_joint_mpjpe.png", "loss_curves.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # A rerun (after a kill, say) skips every finished run and only rebuilds the report.
    (out / "report.md").unlink()
    assert eval_report.main(argv) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["runs_done"] == 0 and again["runs_skipped"] == len(expected)
    assert (out / "report.md").is_file()
    # Other service settings: only the two *-streaming rows of each set run again.
    assert eval_report.main([*argv, "--service-stride", "8"]) == 0
    third = json.loads(capsys.readouterr().out)
    assert third["runs_done"] == 4 and third["runs_skipped"] == len(expected) - 4
    report = json.loads((out / "report.json").read_text())
    assert report["sets"]["cmu"]["baseline-streaming"]["settings"]["stride"] == 8


def test_bad_stride_and_history_are_clear_errors(layout: dict[str, Path]) -> None:
    bad = layout["root"] / "bad.jsonl"
    bad.write_text('{"part": "pae"}\n')
    with pytest.raises(ValueError, match=r"bad\.jsonl:1"):
        eval_report.plot_losses([bad], layout["root"] / "x.png")
    with pytest.raises(SystemExit):
        eval_report.parse_args(["--checkpoints", "c", "--out", "o", "--sets", "cmu"])


def test_switch_rows_flip_the_shipped_setting(tmp_path: Path) -> None:
    """A model that ships with phase guidance off gets a with-phase-guidance row (turned on);
    the switches it ships on get no-* rows."""
    run = tiny()
    sp = dataclasses.replace(
        run.sampler, guidance=dataclasses.replace(run.sampler.guidance, phase=False)
    )
    save_checkpoint(tmp_path / "s2fusion.pt", S2Fusion(run.model, sp), train=run.train)
    rows = {
        v.name: v.settings.overrides for v in eval_report._switch_rows(tmp_path / "s2fusion.pt", 8)
    }
    assert rows == {
        "no-prior": {"use_prior": False},
        "no-penetration-guidance": {"guidance.penetration": False},
        "with-phase-guidance": {"guidance.phase": True},
        "no-hand-alignment": {"align_hands": False},
        "no-foot-alignment": {"align_feet": False},
    }
    missing = eval_report._switch_rows(tmp_path / "absent.pt", 8)
    assert [v.name for v in missing][2] == "no-phase-guidance"
