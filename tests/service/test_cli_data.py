"""`s2stream data inspect|convert` on the bundled CMU walk, through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model import rotations_np as rot
from model.data.clip import SmplClip
from model.skeleton import forward_kinematics_np
from service.cli import main

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "cmu"
AMC, ASF = ASSETS / "02_01.amc.gz", ASSETS / "02.asf"


def test_inspect_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "inspect", str(AMC), "--asf", str(ASF), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["frames"], out["fps"], out["num_joints"]) == (343, 120.0, 31)
    assert out["duration_s"] == pytest.approx(343 / 120, abs=1e-3)
    assert out["smpl_map"]["left_knee"] == "ltibia"
    assert out["joints"][2] == {"name": "lfemur", "parent": "lhipjoint", "parent_index": 1}


def test_inspect_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["data", "inspect", str(AMC)]) == 0
    text = capsys.readouterr().out
    assert "343 @ 120 fps" in text and "left_wrist       <- lwrist" in text


def test_convert_writes_a_loadable_30hz_clip(tmp_path: Path, capsys) -> None:
    out = tmp_path / "walk.npz"
    assert main(["data", "convert", str(AMC), "--asf", str(ASF), "--out", str(out)]) == 0
    assert "86 frames @ 30 fps from 343 @ 120" in capsys.readouterr().out
    clip = SmplClip.load(out)
    assert (clip.num_frames, clip.fps) == (86, 30.0)
    with np.load(out) as z:
        assert z["local_quat"].shape == (86, 22, 4) and z["tracker_quat"].shape == (86, 3, 4)
        np.testing.assert_allclose(np.linalg.norm(z["local_quat"], axis=-1), 1.0, atol=1e-6)
        _, joints = clip.fk()
        np.testing.assert_allclose(z["joints"], joints, atol=1e-5)
    assert clip.meta["source_file"] == str(AMC) and clip.meta["map.pelvis"] == "root"


def test_convert_options(tmp_path: Path) -> None:
    plain, norm, tall = (tmp_path / f"{n}.npz" for n in ("plain", "norm", "tall"))
    base = ["data", "convert", str(AMC), "--body", "male"]
    assert main([*base, "--out", str(plain)]) == 0
    assert main([*base, "--out", str(norm), "--normalize-height"]) == 0
    assert main([*base, "--out", str(tall), "--normalize-height", "2.0"]) == 0
    clips = [SmplClip.load(p) for p in (plain, norm, tall)]
    assert {c.meta["body"] for c in clips} == {"male"}
    scales = [float(c.meta["root_scale"]) for c in clips]
    assert scales[0] == 1.0 and scales[2] > scales[1] > 0
    np.testing.assert_allclose(
        clips[2].root_translation, clips[0].root_translation * scales[2], rtol=1e-5
    )


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["data", "inspect", "missing.bvh"], "missing.bvh"),
        (["data", "convert", str(AMC), "--out", "x.txt"], "x.txt"),
        (["data", "inspect", "notes.txt"], "unknown mocap file type"),
    ],
)
def test_errors_are_one_line(argv, needle, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("s2stream: error:") and needle in err and "\n" not in err


def help_text(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as done:
        main([*argv, "--help"])
    assert done.value.code == 0
    return capsys.readouterr().out


def test_help_lists_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    assert "inspect" in help_text(["data"], capsys) and "convert" in help_text(["data"], capsys)
    assert "--json" in help_text(["data", "inspect"], capsys)
    convert = help_text(["data", "convert"], capsys)
    for option in ("--out", "--asf", "--units", "--body", "--normalize-height", "--fps"):
        assert option in convert
    with pytest.raises(SystemExit) as done:
        main(["data", "convert", str(AMC), "--out", "a.npz", "--normalize-height", "-1"])
    assert done.value.code == 2 and "height must be positive" in capsys.readouterr().err


def test_convert_fk_round_trip_on_an_smpl_bvh(tmp_path: Path) -> None:
    """`data convert` of a BVH of the SMPL skeleton: the saved joints are the file's (1e-5 m)."""
    from tests.model.data.test_retarget import BODY, write_smpl_bvh

    rng = np.random.default_rng(11)
    euler = rng.uniform(-60, 60, size=(12, 22, 3))
    root = rng.normal(size=(12, 3)) + np.array([0.0, 0.9, 0.0])
    bvh, out = tmp_path / "smpl.bvh", tmp_path / "smpl.npz"
    write_smpl_bvh(bvh, euler, root)
    assert main(["data", "convert", str(bvh), "--units", "m", "--out", str(out)]) == 0
    _, expected = forward_kinematics_np(rot.euler_to_matrix(euler, "ZXY"), root, BODY.offsets)
    with np.load(out) as z:
        assert np.abs(z["joints"] - expected).max() < 1e-5
