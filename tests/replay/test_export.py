"""BVH export: a recording's published poses written as BVH and read back by the project's own BVH
reader reproduce the recorded joints; gaps in seq hold the last pose; the CLI and its errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model import rotations_np as rot
from model.data.bvh import read_bvh
from model.data.bvh_write import smpl_bvh_text
from model.skeleton import JOINT_NAMES, NUM_JOINTS, BodyName, forward_kinematics_np, load_body
from replay import schemas as sc
from replay.export import export_bvh, pose_track
from replay.reader import read_recording
from replay.recorder import Recorder
from service.cli import main

# Published seqs: a 3-frame gap after 4, a duplicate of 6 (the first copy wins).
SEQS = [*range(100, 105), 108, 109, 109, *range(110, 120)]


def random_motion(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 22, 4) local quats (up to ~115° per joint, any yaw at the root) and (n, 3) roots."""
    rng = np.random.default_rng(seed)
    axis_angle = rng.normal(scale=0.8, size=(n, NUM_JOINTS, 3))
    axis_angle[:, 0, 1] = rng.uniform(-np.pi, np.pi, n)
    quat = rot.axis_angle_to_quat(axis_angle)
    # Gimbal lock of the file's Z·X·Y order (x = 90°) at the left knee, in frame 0.
    quat[0, 4] = rot.matrix_to_quat(rot.euler_to_matrix(np.array([30.0, 90.0, -20.0]), "ZXY"))
    root = rng.normal(size=(n, 3)) + np.array([0.0, 0.9, 0.0])
    return quat, root


def write_recording(path: Path, body: BodyName = "neutral", joints: bool = True) -> list[int]:
    """A recording whose poses carry the joints FK gives on `body` (float32, as published)."""
    quat, root = random_motion(len(SEQS))
    _, pos = forward_kinematics_np(rot.quat_to_matrix(quat), root, load_body(body).offsets)
    with Recorder(path, sc.SessionMeta("test"), skeleton_offsets=load_body(body).offsets) as rec:
        for i, seq in enumerate(SEQS):
            rec.write_pose(
                sc.PoseRecord(
                    seq=seq,
                    t_capture_ns=1_000_000 * seq,
                    t_publish_ns=1_000_000 * seq + 5,
                    root_translation=root[i].astype(np.float32),
                    rotations=quat[i].astype(np.float32),
                    joints=pos[i].astype(np.float32) if joints else None,
                )
            )
    return SEQS


def expected_joints(path: Path) -> np.ndarray:
    """The recording's joints per seq from the first to the last, each gap holding the last."""
    first: dict[int, np.ndarray] = {}
    for p in read_recording(path).poses:
        assert p.joints is not None
        first.setdefault(p.seq, p.joints)
    out, last = [], first[min(first)]
    for seq in range(min(first), max(first) + 1):
        last = first.get(seq, last)
        out.append(last)
    return np.stack(out)


def reimported_joints(bvh: Path, units: str | None) -> np.ndarray:
    clip = read_bvh(bvh, units=units)
    order = [clip.joint_names.index(name) for name in JOINT_NAMES]
    return clip.global_positions[:, order]


@pytest.mark.parametrize(("units", "body"), [("m", "neutral"), ("cm", "neutral"), ("m", "male")])
def test_reimported_fk_matches_the_recorded_joints(
    tmp_path: Path, units: str, body: BodyName
) -> None:
    mcap = tmp_path / "rec.mcap"
    write_recording(mcap, body)
    result = export_bvh(mcap, tmp_path / "take.bvh", units=units)
    assert result.body == body  # found from the recorded joints' bone lengths
    assert (result.first_seq, result.frames, result.held) == (100, 20, 3)
    want = expected_joints(mcap)
    for guess in (units, None):  # the reader's unit guess also finds the file's unit
        got = reimported_joints(tmp_path / "take.bvh", guess)
        err_mm = 1000 * np.linalg.norm(got - want, axis=-1).max()
        assert got.shape == want.shape and err_mm < 1.0, f"max error {err_mm:.4f} mm"


def test_the_wrong_body_does_not_match(tmp_path: Path) -> None:
    mcap = tmp_path / "rec.mcap"
    write_recording(mcap, "male")
    export_bvh(mcap, tmp_path / "take.bvh", body="neutral")
    got = reimported_joints(tmp_path / "take.bvh", "m")
    assert 1000 * np.linalg.norm(got - expected_joints(mcap), axis=-1).max() > 5.0


def test_bvh_text_structure_and_frame_time(tmp_path: Path) -> None:
    quat, root = random_motion(3)
    text = smpl_bvh_text(quat, root, load_body().offsets, frame_time=1 / 30)
    lines = text.splitlines()
    assert lines[:3] == ["HIERARCHY", "ROOT pelvis", "{"]
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" in text
    assert text.count("JOINT ") == NUM_JOINTS - 1 and text.count("End Site") == 5
    motion = lines.index("MOTION")
    assert lines[motion + 1 : motion + 3] == ["Frames: 3", "Frame Time: 0.03333333"]
    assert all(len(ln.split()) == 6 + 3 * (NUM_JOINTS - 1) for ln in lines[motion + 3 :])
    assert read_bvh_text_fps(tmp_path, text) == 30.0


def read_bvh_text_fps(tmp_path: Path, text: str) -> float:
    path = tmp_path / "t.bvh"
    path.write_text(text)
    return read_bvh(path).fps


def test_euler_decomposition_inverts_the_readers_composition() -> None:
    quat, _ = random_motion(50, seed=3)
    m = rot.quat_to_matrix(quat)
    back = rot.euler_to_matrix(rot.matrix_to_euler_zxy(m), "ZXY")
    assert np.abs(back - m).max() < 1e-9  # includes the gimbal-locked knee


def test_pose_track_holds_gaps_and_sorts() -> None:
    quat, root = random_motion(3)
    poses = [sc.PoseRecord(s, 0, 0, root[i], quat[i]) for i, s in enumerate([7, 3, 4])]
    track = pose_track(poses)
    assert track.first_seq == 3 and track.held == 2
    assert np.array_equal(track.root_translation, root[[1, 2, 2, 2, 0]])


def test_cli_exports_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mcap = tmp_path / "rec.mcap"
    write_recording(mcap, joints=False)
    out = tmp_path / "take.bvh"
    assert main(["export", str(mcap), "--out", str(out), "--units", "cm"]) == 0
    said = capsys.readouterr().out
    assert "20 frames" in said and "3 held" in said and "neutral body" in said
    clip = read_bvh(out)
    assert clip.units_guess == "cm" and clip.num_frames == 20 and clip.fps == 30.0


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    Recorder(empty, sc.SessionMeta("test")).close()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    for path, why in [
        (empty, "no published poses"),
        (junk, "not an MCAP file"),
        (tmp_path / "missing.mcap", "does not exist"),
    ]:
        assert main(["export", str(path), "--out", str(tmp_path / "x.bvh")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and why in err, err
    assert not (tmp_path / "x.bvh").exists()
