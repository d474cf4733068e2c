"""Retargeting onto SMPL-22 on synthetic sources whose answer is known, plus a real CMU clip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model import rotations_np as rot
from model.data.asf_amc import read_amc
from model.data.bvh import read_bvh
from model.data.mocap import MocapClip
from model.data.readers import read_mocap
from model.data.retarget import retarget
from model.skeleton import JOINT_NAMES, PARENTS, forward_kinematics_np, load_body

ASSETS = Path(__file__).resolve().parents[3] / "assets"
BODY = load_body("neutral")


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def smpl_motion(frames: int, seed: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations and positions of random poses on the SMPL skeleton (bones x scale)."""
    rng = np.random.default_rng(seed)
    local = rot.axis_angle_to_matrix(rng.normal(size=(frames, 22, 3)) * 0.6)
    root = rng.normal(size=(frames, 3)) + np.array([0.0, 1.0, 0.0])
    return forward_kinematics_np(local, root, BODY.offsets * scale)


def offset_spread_deg(r_src: np.ndarray, r_smpl: np.ndarray) -> float:
    """Largest angle between the per-frame offsets R_src^T R_smpl and the first frame's."""
    off = np.swapaxes(r_src, -1, -2) @ r_smpl
    return float(np.degrees(rot.geodesic_angle(off[:1], off)).max())


def test_rotated_smpl_source_bones_and_positions_match() -> None:
    """SMPL-shaped source, world rotated, each joint frame turned by an arbitrary constant."""
    rng = np.random.default_rng(1)
    g, p = smpl_motion(40, seed=2)
    world = rot.axis_angle_to_matrix(np.array([0.4, 2.0, -0.3]))
    g, p = world @ g, np.einsum("ij,tkj->tki", world, p)
    frames = g @ rot.axis_angle_to_matrix(rng.normal(size=(22, 3)))
    names = [f"rig:{n}" for n in JOINT_NAMES]  # not plain SMPL names: frames are not SMPL's
    clip = MocapClip("smpl", names, list(PARENTS), BODY.offsets, p, frames, 30.0, "t", "m")
    out = retarget(clip)
    g_out, p_out = out.fk()
    parents = list(PARENTS[1:])
    bones_out, bones_src = p_out[:, 1:] - p_out[:, parents], p[:, 1:] - p[:, parents]
    np.testing.assert_allclose(unit(bones_out), unit(bones_src), atol=1e-6, rtol=0)
    np.testing.assert_allclose(p_out, p, atol=1e-9)
    for j in (15, 20, 21):  # tracker joints: the source's frame up to one constant
        assert offset_spread_deg(frames[:, j], g_out[:, j]) < 1e-6


BANDAI_OF_SMPL = {  # Bandai name -> the SMPL joint it stands on (no spine2: interpolated)
    "Hips": 0, "Spine": 3, "Chest": 9, "Neck": 12, "Head": 15,
    "Shoulder_L": 13, "UpperArm_L": 16, "LowerArm_L": 18, "Hand_L": 20,
    "Shoulder_R": 14, "UpperArm_R": 17, "LowerArm_R": 19, "Hand_R": 21,
    "UpperLeg_L": 1, "LowerLeg_L": 4, "Foot_L": 7, "Toes_L": 10,
    "UpperLeg_R": 2, "LowerLeg_R": 5, "Foot_R": 8, "Toes_R": 11,
}  # fmt: skip


def rig_like(
    mapping: dict[str, int],
    frames: int,
    seed: int,
    scale: float = 1.15,
    root: str = "joint_Root",
    parent_of: dict[str, str] | None = None,
) -> tuple[MocapClip, np.ndarray]:
    """A source rig on a subset of SMPL joints (mapping: its name -> SMPL joint), a root above
    them, bigger bones, and local axes that are not world axes (offsets in frames turned by a
    random constant). Parents follow SMPL's unless `parent_of` says otherwise."""
    rng = np.random.default_rng(seed)
    g, p = smpl_motion(frames, seed, scale)
    names = [root, *mapping]
    smpl_idx = list(mapping.values())
    parents = [-1]
    for name, j in mapping.items():
        a = PARENTS[j]
        while a >= 0 and a not in smpl_idx:
            a = PARENTS[a]
        parents.append(1 + smpl_idx.index(a) if a >= 0 else 0)
        if parent_of and name in parent_of:
            parents[-1] = names.index(parent_of[name])
    turn = rot.axis_angle_to_matrix(rng.normal(size=(len(names), 3)) * 2.0)
    pos = np.concatenate([p[:, :1] * np.array([1.0, 0.0, 1.0]), p[:, smpl_idx]], 1)
    glob = np.concatenate([g[:, :1], g[:, smpl_idx]], 1) @ turn
    offsets = np.zeros((len(names), 3))
    for i in range(1, len(names)):  # the rest offsets as a BVH would store them: in local axes
        offsets[i] = turn[parents[i]].T @ (pos[0, i] - pos[0, parents[i]])
    return MocapClip("rig", names, parents, offsets, pos, glob, 30.0, "bvh", "cm"), p


def bandai_like(frames: int, seed: int, scale: float = 1.15) -> tuple[MocapClip, np.ndarray]:
    """A Bandai-named source: joint_Root above Hips, two spine joints."""
    return rig_like(BANDAI_OF_SMPL, frames, seed, scale)


BIPED_OF_SMPL = {
    "Bip01 Pelvis": 0, "Bip01 Spine": 3, "Bip01 Spine1": 6, "Bip01 Neck": 12, "Bip01 Head": 15,
    **{f"Bip01 {s} {n}": j for s, off in (("L", 0), ("R", 1)) for n, j in (
        ("Thigh", 1 + off), ("Calf", 4 + off), ("Foot", 7 + off), ("Toe0", 10 + off),
        ("Clavicle", 13 + off), ("UpperArm", 16 + off), ("Forearm", 18 + off),
        ("Hand", 20 + off))},
}  # fmt: skip


def test_biped_rig_with_clavicles_on_the_neck() -> None:
    """3ds Max Biped: no spine3 joint (arms branch at the neck): spine3 is interpolated, and every
    limb bone still matches; the head and hands keep one constant offset."""
    clip, _ = rig_like(
        BIPED_OF_SMPL, 40, seed=9, root="Bip01",
        parent_of={"Bip01 L Clavicle": "Bip01 Neck", "Bip01 R Clavicle": "Bip01 Neck"},
    )  # fmt: skip
    out = retarget(clip)
    assert out.meta["map.spine3"] == "<between spine2 and neck>"
    g_out, p_out = out.fk()
    src = {name: clip.global_positions[:, i] for i, name in enumerate(clip.joint_names)}
    for a, b, sa, sb in [("Bip01 L Thigh", "Bip01 L Calf", 1, 4), ("Bip01 R Calf", "Bip01 R Foot",
                         5, 8), ("Bip01 L UpperArm", "Bip01 L Forearm", 16, 18),
                         ("Bip01 R Forearm", "Bip01 R Hand", 19, 21), ("Bip01 Neck", "Bip01 Head",
                         12, 15)]:  # fmt: skip
        cos = (unit(src[b] - src[a]) * unit(p_out[:, sb] - p_out[:, sa])).sum(-1)
        assert np.all(cos > 1 - 1e-12), (a, b)
    for name, j in (("Bip01 Head", 15), ("Bip01 L Hand", 20), ("Bip01 R Hand", 21)):
        r_src = clip.global_rotations[:, clip.joint_names.index(name)]
        assert offset_spread_deg(r_src, g_out[:, j]) < 1e-6


def test_bandai_like_source_with_non_t_pose_axes() -> None:
    clip, _ = bandai_like(60, seed=3)
    out = retarget(clip)
    g_out, p_out = out.fk()
    src = {name: clip.global_positions[:, i] for i, name in enumerate(clip.joint_names)}
    pairs = [
        ("UpperLeg_L", "LowerLeg_L", 1, 4), ("LowerLeg_R", "Foot_R", 5, 8),
        ("Foot_L", "Toes_L", 7, 10), ("UpperArm_R", "LowerArm_R", 17, 19),
        ("LowerArm_L", "Hand_L", 18, 20), ("Neck", "Head", 12, 15),
        ("Shoulder_L", "UpperArm_L", 13, 16), ("Spine", "Chest", 3, 6), ("Spine", "Chest", 6, 9),
    ]  # fmt: skip
    for a, b, sa, sb in pairs:
        cos = (unit(src[b] - src[a]) * unit(p_out[:, sb] - p_out[:, sa])).sum(-1)
        assert np.all(cos > 1 - 1e-12), (a, b)
    for name, j in (("Head", 15), ("Hand_L", 20), ("Hand_R", 21)):
        r_src = clip.global_rotations[:, clip.joint_names.index(name)]
        assert offset_spread_deg(r_src, g_out[:, j]) < 1e-6
    # Root = the source pelvis; the 15 % bigger source is measured as such.
    np.testing.assert_allclose(out.root_translation, src["Hips"], atol=1e-12)
    assert float(out.meta["source_height_m"]) == pytest.approx(1.15 * BODY.height, rel=0.02)
    assert out.meta["map.spine2"] == "<between spine1 and spine3>"


def test_height_normalisation_scales_the_root_translation() -> None:
    clip, _ = bandai_like(20, seed=4, scale=1.25)
    plain = retarget(clip)
    norm = retarget(clip, normalize_height=True)
    tall = retarget(clip, normalize_height=2.0)
    s_norm, s_tall = float(norm.meta["root_scale"]), float(tall.meta["root_scale"])
    assert s_norm == pytest.approx(1 / 1.25, rel=0.02)
    assert s_tall / s_norm == pytest.approx(2.0 / BODY.height)
    np.testing.assert_allclose(norm.root_translation, plain.root_translation * s_norm, rtol=1e-5)
    np.testing.assert_allclose(norm.local_quat, plain.local_quat)
    with pytest.raises(ValueError, match="positive height"):
        retarget(clip, normalize_height=-1.0)


def write_smpl_bvh(path: Path, euler_deg: np.ndarray, root: np.ndarray) -> None:
    """A BVH of the SMPL skeleton itself (metres), ZXY Euler channels."""
    children: dict[int, list[int]] = {j: [] for j in range(22)}
    for j in range(1, 22):
        children[PARENTS[j]].append(j)
    lines = ["HIERARCHY"]
    order: list[int] = []  # BVH joints in file (depth-first) order

    def joint(j: int, depth: int) -> None:
        order.append(j)
        pad = "  " * depth
        kind = "ROOT" if j == 0 else "JOINT"
        lines.append(f"{pad}{kind} {JOINT_NAMES[j]}")
        lines.append(f"{pad}{{")
        off = np.zeros(3) if j == 0 else BODY.offsets[j]
        lines.append(f"{pad}  OFFSET {off[0]:.9f} {off[1]:.9f} {off[2]:.9f}")
        ch = "Xposition Yposition Zposition " if j == 0 else ""
        lines.append(f"{pad}  CHANNELS {6 if j == 0 else 3} {ch}Zrotation Xrotation Yrotation")
        for c in children[j]:
            joint(c, depth + 1)
        if not children[j]:
            lines.extend(
                [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 0.05 0", f"{pad}  }}"]
            )
        lines.append(f"{pad}}}")

    joint(0, 0)
    lines += ["MOTION", f"Frames: {len(root)}", "Frame Time: 0.0333333"]
    for t in range(len(root)):
        values = [*root[t], *euler_deg[t, order].reshape(-1)]
        lines.append(" ".join(f"{v:.9f}" for v in values))
    path.write_text("\n".join(lines) + "\n")


def test_fk_round_trip_through_a_bvh_file(tmp_path: Path) -> None:
    """BVH of the SMPL skeleton -> reader -> retarget -> FK = the file's joints (1e-5 m)."""
    rng = np.random.default_rng(5)
    frames = 30
    euler = rng.uniform(-70, 70, size=(frames, 22, 3))
    root = rng.normal(size=(frames, 3)) + np.array([0.0, 0.9, 0.0])
    path = tmp_path / "smpl.bvh"
    write_smpl_bvh(path, euler, root)
    clip = read_bvh(path, units="m")
    local = rot.euler_to_matrix(euler, "ZXY")
    _, expected = forward_kinematics_np(
        local, root, BODY.offsets
    )  # the file's joints, ground truth
    out = retarget(clip)
    _, p_out = out.fk()
    assert np.abs(p_out - expected).max() < 1e-5


def test_cmu_walk_resampled_and_sane() -> None:
    clip = read_amc(ASSETS / "cmu" / "02_01.amc.gz", asf=ASSETS / "cmu" / "02.asf")
    out = retarget(clip)
    assert clip.fps == 120.0 and out.fps == 30.0
    assert out.num_frames == (clip.num_frames - 1) // 4 + 1
    _, p = out.fk()
    assert np.all(p[:, 15, 1] > p[:, 0, 1]) and np.all(p[:, 0, 1] > p[:, 7, 1])
    src = clip.global_positions[::4]
    for smpl_j, same, other in ((20, "lwrist", "rwrist"), (8, "rfoot", "lfoot")):
        near = np.linalg.norm(p[:, smpl_j] - src[:, clip.index(same)], axis=-1)
        far = np.linalg.norm(p[:, smpl_j] - src[:, clip.index(other)], axis=-1)
        assert np.all(near < far)


def test_bad_clips_are_refused() -> None:
    clip, _ = bandai_like(5, seed=6)
    clip.joint_names[clip.joint_names.index("LowerArm_L")] = "Thing"
    with pytest.raises(ValueError, match="left_elbow"):
        retarget(clip)
    clip, _ = bandai_like(5, seed=6)
    clip.global_positions[2, 3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        retarget(clip)


def test_amass_npz_round_trip_keeps_rotations(tmp_path: Path) -> None:
    """An SMPL-22 source on the same body passes through: positions and local rotations kept."""
    rng = np.random.default_rng(7)
    frames = 13
    poses = np.zeros((frames, 156))
    poses[:, :66] = rng.normal(size=(frames, 66)) * 0.4
    path = tmp_path / "seq.npz"
    np.savez(path, poses=poses, trans=rng.normal(size=(frames, 3)), betas=np.zeros(16),
             gender="male", mocap_framerate=60.0)  # fmt: skip
    clip = read_mocap(path)
    out = retarget(clip, body="male")
    assert out.num_frames == 7  # 60 -> 30 Hz: every other frame
    _, p_out = out.fk()
    assert np.abs(p_out - clip.global_positions[::2]).max() < 1e-5
    local = rot.axis_angle_to_matrix(poses[::2, :66].reshape(-1, 22, 3))
    angle = rot.geodesic_angle(out.local_matrix[:, 1:], local[:, 1:])  # joint 0: Z-up -> Y-up
    assert np.degrees(angle).max() < 1e-4


def test_hinge_twist_recovered_from_a_rotated_rig() -> None:
    """Knees and elbows that bend as hinges: the twist offsets of legs and arms are recovered,
    so their SMPL rotations match the truth, not only their bone directions."""
    rng = np.random.default_rng(8)
    frames = 120
    aa = rng.normal(size=(frames, 22, 3)) * 0.25
    for knee in (4, 5):
        aa[:, knee] = [1.0, 0.0, 0.0] * rng.uniform(0.0, 1.5, size=(frames, 1))
    for elbow, sign in ((18, -1.0), (19, 1.0)):
        aa[:, elbow] = [0.0, sign, 0.0] * rng.uniform(0.0, 1.5, size=(frames, 1))
    g, p = forward_kinematics_np(rot.axis_angle_to_matrix(aa), np.zeros((frames, 3)), BODY.offsets)
    frames_src = g @ rot.axis_angle_to_matrix(rng.normal(size=(22, 3)))
    names = [f"rig:{n}" for n in JOINT_NAMES]
    clip = MocapClip("hinge", names, list(PARENTS), BODY.offsets, p, frames_src, 30.0, "t", "m")
    g_out, _ = retarget(clip).fk()
    limbs = [1, 2, 4, 5, 16, 17, 18, 19]
    err = np.degrees(rot.geodesic_angle(g_out[:, limbs], g[:, limbs]))
    assert err.max() < 1.5
