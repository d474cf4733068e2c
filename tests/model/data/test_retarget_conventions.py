"""Retargeting the skeletons users bring: synthetic BVH files in each tool's convention
(`conventions.py`: CMU's two BVH flavours, Mixamo, LAFAN1, Rokoko, Blender Rigify, SlimeVR, a Z-up
file) map onto SMPL-22 as expected, and every SMPL bone follows the source bone of the test's own
forward kinematics. Also: placeholder joints, mapping errors, and the up axis."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from model.data.mocap import MocapClip
from model.data.naming import map_joints
from model.data.readers import detect_up_axis, read_mocap
from model.data.retarget import retarget
from service.cli import main
from tests.model.data.conventions import (
    CMU_BVH,
    CONVENTIONS,
    LAFAN1,
    MIXAMO,
    RIGIFY,
    ZUP_SMPL,
    Convention,
    Joint,
    body_positions,
    evaluate,
    write_bvh,
)

MAX_P95_DEG = 3.0


@pytest.mark.parametrize("convention", CONVENTIONS, ids=lambda c: c.name)
def test_convention_maps_and_its_bones_follow_the_source(
    convention: Convention, tmp_path: Path
) -> None:
    out = evaluate(convention, tmp_path)
    assert out.joint_map == convention.expected
    assert out.up_axis[0] == convention.up
    assert len(out.bone_deg) >= 13  # limbs, collars, neck-head, and the spine where matched
    angles = np.concatenate(list(out.bone_deg.values()))
    assert np.percentile(angles, 95) <= MAX_P95_DEG, convention.name
    assert out.tracker_spread_deg < 0.01  # head and hands keep one constant offset each


def renamed(c: Convention, old: str, new: str) -> Convention:
    """The convention with one joint renamed (parents follow), expectations left as they were."""
    joints = tuple(
        dataclasses.replace(
            j, name=new if j.name == old else j.name, parent=new if j.parent == old else j.parent
        )
        for j in c.joints
    )
    return dataclasses.replace(c, joints=joints)


def test_cmu_placeholder_hip_joints_give_way_to_their_child(tmp_path: Path) -> None:
    """CMU-BVH's LHipJoint sits on the root: the joint below it is the hip, named or not; without
    offsets to tell, the placeholder would be taken."""
    clip = read_mocap(write_bvh(renamed(CMU_BVH, "LeftHip", "LeftLegRoot"), tmp_path))
    got = map_joints(clip.joint_names, clip.parents, clip.offsets).describe()
    assert (got["left_hip"], got["right_hip"]) == ("LeftLegRoot", "RightHip")
    blind = map_joints(clip.joint_names, clip.parents).describe()
    assert (blind["left_hip"], blind["right_hip"]) == ("LHipJoint", "RHipJoint")


def test_hips_on_the_pelvis_still_retarget(tmp_path: Path) -> None:
    """Hips that the user pins to CMU's placeholders coincide with the pelvis: the knees give the
    pelvis its left-right line, and the legs still follow their bones."""
    clip = read_mocap(write_bvh(CMU_BVH, tmp_path))
    pins = {"left_hip": ["LHipJoint"], "right_hip": ["RHipJoint"]}
    out = retarget(clip, extra_synonyms=pins)
    assert (out.meta["map.left_hip"], out.meta["map.right_hip"]) == ("LHipJoint", "RHipJoint")
    _, p = out.fk()
    src = body_positions(CMU_BVH)
    for smpl_knee, smpl_ankle, knee, ankle in ((4, 7, "LeftKnee", "LeftAnkle"),
                                              (5, 8, "RightKnee", "RightAnkle")):  # fmt: skip
        u, v = p[:, smpl_ankle] - p[:, smpl_knee], src[ankle] - src[knee]
        cos = (u * v).sum(-1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        assert np.all(cos > 1 - 1e-9)


def test_a_missing_joint_is_named_with_its_candidates(tmp_path: Path) -> None:
    clip = read_mocap(write_bvh(renamed(CMU_BVH, "LeftKnee", "LeftThing"), tmp_path))
    with pytest.raises(ValueError, match="left_knee") as info:
        retarget(clip)
    message = str(info.value)
    assert "LeftThing" in message and "right_knee" not in message


def test_convert_reports_a_mapping_failure_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_bvh(renamed(CMU_BVH, "LeftKnee", "LeftThing"), tmp_path)
    assert main(["data", "convert", str(path), "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("s2stream: error: cannot map") and "\n" not in err
    assert "left_knee" in err and "LeftThing" in err and "KeyError" not in err
    assert not (tmp_path / "x.npz").exists()


def test_convert_cmu_bvh_with_placeholder_hips(tmp_path: Path) -> None:
    out = tmp_path / "cmu.npz"
    assert main(["data", "convert", str(write_bvh(CMU_BVH, tmp_path)), "--out", str(out)]) == 0
    with np.load(out) as z:
        meta = dict(zip(z["meta_keys"].tolist(), z["meta_values"].tolist(), strict=True))
    assert meta["map.left_hip"] == "LeftHip" and meta["source_up_axis"] == "y"


@pytest.mark.parametrize("convention", [RIGIFY, ZUP_SMPL], ids=lambda c: c.name)
def test_up_axis_override(convention: Convention, tmp_path: Path) -> None:
    """'z' converts as 'auto' detected; 'y' keeps the file's axes as they are."""
    path = write_bvh(convention, tmp_path)
    auto, as_z, as_y = (read_mocap(path, up_axis=a) for a in ("auto", "z", "y"))
    np.testing.assert_array_equal(auto.global_positions, as_z.global_positions)
    assert as_y.meta["up_axis"] == "y" and as_z.meta["up_axis_reason"] == "given"
    head, pelvis = (as_y.joint_names.index(convention.expected[j]) for j in ("head", "pelvis"))
    rise = as_y.global_positions[:, head] - as_y.global_positions[:, pelvis]
    assert np.all(rise[:, 2] > rise[:, 1])  # untouched: still Z-up
    rise = as_z.global_positions[:, head] - as_z.global_positions[:, pelvis]
    assert np.all(rise[:, 1] > np.abs(rise[:, [0, 2]]).max(-1))


def test_up_axis_option_on_convert(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, out = write_bvh(ZUP_SMPL, tmp_path), tmp_path / "z.npz"
    assert main(["data", "convert", str(path), "--out", str(out), "--up-axis", "y"]) == 0
    with np.load(out) as z:
        meta = dict(zip(z["meta_keys"].tolist(), z["meta_values"].tolist(), strict=True))
    assert meta["source_up_axis"] == "y"
    with pytest.raises(SystemExit) as done:
        main(["data", "convert", str(path), "--out", str(out), "--up-axis", "x"])
    assert done.value.code == 2 and "--up-axis" in capsys.readouterr().err
    with pytest.raises(ValueError, match="up axis"):
        read_mocap(path, up_axis="x")


def lying(clip: MocapClip, about: str = "z") -> MocapClip:
    """The clip turned 90° about Z (a Y-up body's head then points along -X) or about Y (a Z-up
    body's head then points along +X)."""
    turn = {
        "z": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        "y": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    }[about]
    return dataclasses.replace(
        clip,
        global_positions=clip.global_positions @ turn.T,
        global_rotations=turn @ clip.global_rotations,
    )


def test_up_axis_falls_back_to_the_rest_pose(tmp_path: Path) -> None:
    """Motion that is never upright leaves the rest pose to tell (a T-pose: +Y up); a rest pose
    that is no T-pose either (LAFAN1's) leaves the BVH convention."""
    mixamo = lying(read_mocap(write_bvh(MIXAMO, tmp_path)))
    assert detect_up_axis(mixamo) == (
        "y", "detected y: the head is above the feet along +y in the rest pose"
    )  # fmt: skip
    rigify = lying(read_mocap(write_bvh(RIGIFY, tmp_path), up_axis="y"), about="y")
    assert detect_up_axis(rigify) == (
        "z", "detected z: the head is above the feet along +z in the rest pose"
    )  # fmt: skip
    lafan = lying(read_mocap(write_bvh(LAFAN1, tmp_path)))
    assert detect_up_axis(lafan)[1].startswith("assumed y")


def test_up_axis_without_a_head_is_assumed(tmp_path: Path) -> None:
    headless = dataclasses.replace(
        MIXAMO, joints=tuple(j for j in MIXAMO.joints if "Head" not in j.name)
    )
    assert detect_up_axis(read_mocap(write_bvh(headless, tmp_path), up_axis="y")) == (
        "y", "assumed y: no head and feet found to tell"
    )  # fmt: skip


def test_amass_files_take_no_up_axis(tmp_path: Path) -> None:
    path = tmp_path / "seq.npz"
    np.savez(path, poses=np.zeros((3, 156)), trans=np.zeros((3, 3)), betas=np.zeros(16),
             gender="neutral", mocap_framerate=30.0)  # fmt: skip
    assert read_mocap(path).meta["up_axis"].startswith("z")
    with pytest.raises(ValueError, match="up_axis"):
        read_mocap(path, up_axis="z")


def test_fixture_joints_are_well_formed() -> None:
    """Guards the fixtures themselves: unique names, parents listed first, one root."""
    for c in CONVENTIONS:
        names = [j.name for j in c.joints]
        assert len(set(names)) == len(names), c.name
        roots = [j for j in c.joints if j.parent is None]
        assert roots == [c.joints[0]], c.name
        for i, j in enumerate(c.joints[1:], 1):
            assert isinstance(j, Joint) and names.index(j.parent or "") < i, (c.name, j.name)
        assert len(c.expected) == 22, c.name
