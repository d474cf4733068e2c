"""AMASS reader on synthetic files of the AMASS layout: rest pose, root rotation, Z-up, bad keys."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from model.data.amass import read_amass
from model.skeleton import JOINT_NAMES, PARENTS, load_body

T = 3
TRANS = np.array([[0.5, -1.0, 0.2], [0.6, -1.0, 0.2], [0.7, -0.9, 0.25]])  # Z-up metres


def amass_file(tmp_path: Path, name: str = "seq_poses.npz", **override: Any) -> Path:
    data: dict[str, Any] = {
        "poses": np.zeros((T, 156)),
        "trans": TRANS,
        "betas": np.zeros(16),
        "gender": np.array("male"),
        "mocap_framerate": np.array(120.0),
        "dmpls": np.zeros((T, 8)),
    }
    data.update(override)
    data = {k: v for k, v in data.items() if v is not None}
    path = tmp_path / name
    np.savez(path, **data)
    return path


def zup_to_yup(v: np.ndarray) -> np.ndarray:
    """(x, y, z) Z-up → (x, z, -y) Y-up, written out by hand."""
    return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)


def test_zero_pose_is_the_rest_skeleton_turned_into_y_up(tmp_path: Path) -> None:
    clip = read_amass(amass_file(tmp_path))
    rest = load_body("male").rest_joints
    assert clip.joint_names == list(JOINT_NAMES) and clip.parents == list(PARENTS)
    assert clip.fps == 120.0 and clip.num_frames == T and clip.units_guess == "m"
    assert clip.meta["body"] == "male" and clip.name == "seq_poses"
    np.testing.assert_allclose(clip.offsets, load_body("male").offsets)
    # Zero pose in AMASS's Z-up world: the body's canonical +Y axis points along world +Y, i.e.
    # horizontally. The pelvis is at trans + J0 and every joint at trans + rest joint.
    expected = zup_to_yup(rest[None] + TRANS[:, None])
    np.testing.assert_allclose(clip.global_positions, expected, atol=1e-12)
    to_yup = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    np.testing.assert_allclose(clip.global_rotations, np.broadcast_to(to_yup, (T, 22, 3, 3)))


def test_root_plus_90_about_x_stands_the_body_up(tmp_path: Path) -> None:
    poses = np.zeros((T, 156))
    poses[:, 0] = np.pi / 2  # how AMASS stores an upright body in its Z-up world
    clip = read_amass(amass_file(tmp_path, poses=poses))
    rest = load_body("male").rest_joints
    # Upright in Y-up: rest joints about the pelvis, which sits at trans + J0 (converted).
    pelvis = zup_to_yup(TRANS + rest[0])
    expected = pelvis[:, None] + (rest - rest[0])[None]
    np.testing.assert_allclose(clip.global_positions, expected, atol=1e-12)
    np.testing.assert_allclose(
        clip.global_rotations, np.broadcast_to(np.eye(3), (T, 22, 3, 3)), atol=1e-12
    )
    head, feet = clip.global_positions[0, 15, 1], clip.global_positions[0, [10, 11], 1]
    assert (head > feet).all()


def test_body_pose_bends_children_and_hands_are_ignored(tmp_path: Path) -> None:
    poses = np.zeros((T, 156))
    poses[:, 0] = np.pi / 2
    poses[:, 3 * 4] = np.pi / 2  # left knee (joint 4) bends +90° about its x axis
    poses[:, 66:] = 0.7  # hand joints: not part of SMPL-22
    clip = read_amass(amass_file(tmp_path, poses=poses))
    rest = load_body("male").rest_joints
    pos = clip.global_positions[0]
    knee, ankle = pos[4], pos[7]
    shin = rest[7] - rest[4]  # mostly -Y; +90° about X sends -Y to -Z
    np.testing.assert_allclose(ankle - knee, [shin[0], -shin[2], shin[1]], atol=1e-12)
    np.testing.assert_allclose(pos[5] - pos[0], rest[5] - rest[0], atol=1e-12)  # right knee


def test_gender_picks_the_body_and_alternate_rate_key(tmp_path: Path) -> None:
    neutral = read_amass(amass_file(tmp_path, gender=np.array(b"neutral")))
    assert neutral.meta["body"] == "neutral"
    np.testing.assert_allclose(neutral.offsets, load_body("neutral").offsets)
    female = read_amass(amass_file(tmp_path, "f.npz", gender=np.array("female")))
    assert female.meta["body"] == "male"  # no female rest joints are vendored
    alt = read_amass(
        amass_file(tmp_path, "alt.npz", mocap_framerate=None, mocap_frame_rate=np.array(60.0))
    )
    assert alt.fps == 60.0


BAD_AMASS: list[tuple[str, dict[str, Any], str]] = [
    ("no poses", {"poses": None}, "missing key 'poses'"),
    ("no trans", {"trans": None}, "missing key 'trans'"),
    ("no rate", {"mocap_framerate": None}, "missing key 'mocap_framerate'"),
    ("poses 1-D", {"poses": np.zeros(156)}, "key 'poses' must be"),
    ("poses narrow", {"poses": np.zeros((T, 60))}, "key 'poses' must be"),
    ("poses not x3", {"poses": np.zeros((T, 157))}, "key 'poses' must be"),
    ("no frames", {"poses": np.zeros((0, 156)), "trans": np.zeros((0, 3))}, "no frames"),
    ("trans shape", {"trans": np.zeros((T + 1, 3))}, "key 'trans' must be (3, 3)"),
    ("nan poses", {"poses": np.full((T, 156), np.nan)}, "key 'poses' has NaN"),
    ("inf trans", {"trans": np.full((T, 3), np.inf)}, "key 'trans' has NaN or inf"),
    ("text poses", {"poses": np.array(["a"] * T)}, "key 'poses' is not numeric"),
    ("bad rate", {"mocap_framerate": np.array(0.0)}, "key 'mocap_framerate' must be"),
    ("bad gender", {"gender": np.array("robot")}, "key 'gender'"),
]


@pytest.mark.parametrize(("case", "override", "needle"), BAD_AMASS, ids=[c[0] for c in BAD_AMASS])
def test_malformed_amass_names_file_and_key(
    tmp_path: Path, case: str, override: dict[str, Any], needle: str
) -> None:
    path = amass_file(tmp_path, **override)
    with pytest.raises(ValueError) as info:
        read_amass(path)
    assert str(info.value).startswith(f"{path}: "), str(info.value)
    assert needle in str(info.value), str(info.value)


def test_not_an_npz(tmp_path: Path) -> None:
    path = tmp_path / "junk.npz"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match=r"junk\.npz: not a readable npz"):
        read_amass(path)
    obj = tmp_path / "obj.npz"
    np.savez(obj, poses=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"obj\.npz: key 'poses' cannot be read"):
        read_amass(obj)
    single = tmp_path / "single.npz"
    with single.open("wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(ValueError, match=r"single\.npz: not an npz archive"):
        read_amass(single)
