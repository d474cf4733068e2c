"""Metrics against values worked out by hand (model/metrics.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from model import metrics
from model import rotations_np as rot
from model.skeleton import forward_kinematics_np, load_body

FPS = 30.0


def _walk(t_frames: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A real-looking motion: random small local rotations on the neutral body, pelvis at 0.9 m."""
    rng = np.random.default_rng(seed)
    aa = np.cumsum(rng.normal(scale=0.02, size=(t_frames, 22, 3)), axis=0)
    local = rot.axis_angle_to_matrix(aa)
    root = np.zeros((t_frames, 3))
    root[:, 1] = 0.9
    root[:, 2] = np.arange(t_frames) * 0.04
    _, joints = forward_kinematics_np(local, root, load_body("neutral").offsets)
    return local, joints


def test_perfect_prediction_is_zero_error() -> None:
    local, joints = _walk()
    out = metrics.compute_all(pred_joints=joints, gt_joints=joints, pred_rot=local, gt_rot=local)
    for key in ("mpjre_deg", "mpjre_agrol_deg", "mpjpe_mm", "mpjve_mm_s", "hand_pe_mm"):
        assert out[key] == pytest.approx(0.0, abs=1e-6)
    assert out["jitter_m_s3"] == pytest.approx(out["gt_jitter_m_s3"])


def test_mpjre_of_one_joint_turned_90_degrees() -> None:
    local, _ = _walk()
    turn = rot.axis_angle_to_matrix(np.array([0.0, 0.0, math.pi / 2]))
    pred = local.copy()
    pred[:, 5] = local[:, 5] @ turn  # right knee off by exactly 90°
    # Geodesic: 90° on one joint of 22 in every frame.
    assert metrics.mpjre_deg(pred, local) == pytest.approx(90.0 / 22)


def test_mpjre_agrol_variant_from_identity() -> None:
    t_frames = 10
    gt = np.broadcast_to(np.eye(3), (t_frames, 22, 3, 3)).copy()
    pred = gt.copy()
    pred[:, 3] = rot.axis_angle_to_matrix(np.array([0.0, math.pi / 2, 0.0]))
    # Axis-angle differs by (0, π/2, 0) on one joint: mean |component| = 90° / (22 · 3).
    assert metrics.mpjre_agrol_deg(pred, gt) == pytest.approx(90.0 / 66)
    assert metrics.mpjre_deg(pred, gt) == pytest.approx(90.0 / 22)


def test_mpjre_agrol_wraps_component_differences() -> None:
    # 170° and -170° about Z are 20° apart; their z components differ by 340°, wrapped to 20°.
    gt = np.broadcast_to(np.eye(3), (4, 22, 3, 3)).copy()
    pred = gt.copy()
    gt[:, 0] = rot.axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(170)]))
    pred[:, 0] = rot.axis_angle_to_matrix(np.array([0.0, 0.0, math.radians(-170)]))
    assert metrics.mpjre_agrol_deg(pred, gt) == pytest.approx(20.0 / 66)
    assert metrics.mpjre_deg(pred, gt) == pytest.approx(20.0 / 22)


def test_position_errors_of_a_10mm_offset_on_one_wrist() -> None:
    _, gt = _walk()
    pred = gt.copy()
    pred[:, 20, 0] += 0.010  # left wrist off by 10 mm in x in every frame
    out = metrics.compute_all(pred_joints=pred, gt_joints=gt)
    assert out["mpjpe_mm"] == pytest.approx(10.0 / 22)
    assert out["hand_pe_mm"] == pytest.approx(10.0 / 2)
    assert out["upper_pe_mm"] == pytest.approx(10.0 / 13)
    assert out["lower_pe_mm"] == pytest.approx(0.0)
    assert out["root_pe_mm"] == pytest.approx(0.0)
    # A constant offset has no velocity error.
    assert out["mpjve_mm_s"] == pytest.approx(0.0, abs=1e-6)


def test_mpjve_of_a_drifting_joint() -> None:
    _, gt = _walk()
    pred = gt.copy()
    pred[:, 3, 2] += 0.001 * np.arange(len(gt))  # spine drifts 1 mm per frame = 30 mm/s
    assert metrics.mpjve_mm_s(pred, gt, FPS) == pytest.approx(30.0 / 22)


def test_jitter_of_a_cubic_and_of_a_sinusoid() -> None:
    t = np.arange(50) / FPS
    joints = np.zeros((50, 22, 3))
    joints[:, 7, 0] = 0.5 * t**3  # third derivative 3 m/s³, exact for third differences
    assert metrics.jitter_m_s3(joints, FPS) == pytest.approx(3.0 / 22)

    # x = A sin(ω t) with ω Δt = π/2. The third forward difference of e^{iωt} is
    # (2i sin(ωΔt/2))³ e^{iω(t + 3Δt/2)}, so |Δ³x_k| = 8 A sin³(π/4) |cos(kπ/2 + 3π/4)|
    # = 8 A (√2/2)³ (√2/2) = 2 A in every frame: jitter = 2 A fps³ on that joint.
    amp = 0.01
    joints = np.zeros((41, 22, 3))
    joints[:, 15, 1] = amp * np.sin(np.arange(41) * math.pi / 2)
    expected = 2 * amp * FPS**3 / 22  # 540 m/s³ on the head, over 22 joints
    assert metrics.jitter_m_s3(joints, FPS) == pytest.approx(expected)
    out = metrics.compute_all(pred_joints=joints, gt_joints=np.zeros_like(joints))
    assert out["jitter_1e2_m_s3"] == pytest.approx(expected / 100)
    assert out["gt_jitter_m_s3"] == 0.0


def _standing_feet(t_frames: int) -> np.ndarray:
    """All joints high above the floor except as set by the caller."""
    joints = np.zeros((t_frames, 22, 3))
    joints[..., 1] = 1.0
    return joints


def test_foot_skating_of_a_sliding_ankle() -> None:
    t_frames = 31
    joints = _standing_feet(t_frames)
    # Left ankle 0.04 m above the floor (h = 0.08: weight 2 − 2^0.5), sliding 0.3 m/s in x.
    joints[:, 7, 1] = 0.04
    joints[:, 7, 0] = 0.01 * np.arange(t_frames)
    # Right foot on the floor but still: counts as contact, adds nothing.
    joints[:, 11, 1] = 0.0
    # Left foot sliding fast at 0.05 m, above its h = 0.04: not a contact.
    joints[:, 10, 1] = 0.05
    joints[:, 10, 2] = 0.05 * np.arange(t_frames)
    expected = 10.0 * (2 - math.sqrt(2)) / 4  # 10 mm/step × weight, mean over 4 joints
    assert metrics.foot_skating_mm(joints) == pytest.approx(expected)
    # Lifting the floor by 0.02 m puts the ankle at 0.02 m: weight 2 − 2^0.25, and the still
    # foot below the floor still adds no displacement; the left foot is now in contact at 0.03 m.
    lifted = (10.0 * (2 - 2**0.25) + 50.0 * (2 - 2**0.75)) / 4
    assert metrics.foot_skating_mm(joints, floor_height=0.02) == pytest.approx(lifted)


def test_foot_skating_weights_each_step_by_its_start_height() -> None:
    joints = _standing_feet(3)
    joints[:, 7, 1] = (0.12, 0.04, 0.0)  # left ankle landing while sliding 10 mm per frame
    joints[:, 7, 0] = (0.0, 0.01, 0.02)
    # Step 0→1 starts at 0.12 m > h: no contact. Step 1→2 starts at 0.04 m: weight 2 − √2.
    expected = 10.0 * (2 - math.sqrt(2)) / (4 * 2)
    assert metrics.foot_skating_mm(joints) == pytest.approx(expected)


def test_foot_skating_ignores_vertical_motion() -> None:
    joints = _standing_feet(10)
    joints[:, 8, 1] = 0.01 * (np.arange(10) % 2)  # right ankle bobbing on the spot
    assert metrics.foot_skating_mm(joints) == 0.0


def test_penetration_rate_against_the_floor() -> None:
    joints = _standing_feet(10)
    joints[:, 10, 1] = 0.0  # left foot on the floor
    joints[2, 10, 1] = -0.03  # 3 cm below the floor: counts
    joints[5, 4, 1] = -0.015  # knee 1.5 cm below: within the 2 cm margin
    joints[7:, 8, 1] = -0.025  # ankle through the floor in frames 7, 8, 9
    assert metrics.penetration_rate(joints) == pytest.approx(4 / 10)
    # A floor 0.5 m lower: nothing is below it.
    assert metrics.penetration_rate(joints, floor_height=-0.5) == 0.0


def test_penetration_rate_inside_a_trimesh_box() -> None:
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation((2.0, 0.5, 0.0))  # a 1 m crate standing on the floor at x = 2

    def sdf(points: np.ndarray) -> np.ndarray:
        return trimesh.proximity.signed_distance(box, points)

    joints = _standing_feet(8)
    joints[:, :, 0] = -5.0  # well away from the crate
    joints[1, 4] = (2.0, 0.5, 0.0)  # knee at the crate's centre: 0.5 m deep
    joints[3, 11] = (1.55, 0.3, 0.0)  # foot 5 cm inside the crate's face at x = 1.5
    joints[6, 7] = (1.51, 0.3, 0.0)  # ankle 1 cm inside: within the margin
    joints[7, 7] = (1.45, 0.3, 0.0)  # ankle 5 cm outside
    assert metrics.penetration_rate(joints, signed_distance=sdf) == pytest.approx(2 / 8)
    assert metrics.penetration_rate(joints) == 0.0  # floor only: no frame below it


def test_seam_jump_of_known_size() -> None:
    t_frames = 90
    joints = np.zeros((t_frames, 22, 3))
    joints[..., 2] = (0.02 * np.arange(t_frames))[:, None]  # walking 2 cm per frame
    joints[30:, :, 2] += 0.05  # a 5 cm jump into the chunk starting at 30
    joints[60:, :, 2] += 0.03  # and 3 cm into the chunk starting at 60
    # Across seams: 70 mm and 50 mm steps, mean 60; within: 20 mm.
    assert metrics.seam_jump_mm(joints, [30, 60]) == pytest.approx(40.0)
    # A clean stream has no seam jump.
    joints = np.zeros((t_frames, 22, 3))
    joints[..., 2] = (0.02 * np.arange(t_frames))[:, None]
    assert metrics.seam_jump_mm(joints, [30, 60]) == pytest.approx(0.0, abs=1e-9)


def test_seam_jump_rejects_bad_seams() -> None:
    joints = np.zeros((10, 22, 3))
    for bad in ([], [0], [10]):
        with pytest.raises(ValueError, match="seams"):
            metrics.seam_jump_mm(joints, bad)


def test_compute_all_keys_carry_units() -> None:
    local, joints = _walk()
    out = metrics.compute_all(
        pred_joints=joints + 0.01, gt_joints=joints, pred_rot=local, gt_rot=local, seams=[20]
    )
    units = ("_deg", "_mm", "_mm_s", "_m_s3", "_pct")
    assert all(key.endswith(units) for key in out)
    assert {"mpjre_deg", "mpjre_agrol_deg", "fs_mm", "penetration_pct", "seam_jump_mm"} <= set(out)
    assert all(isinstance(v, float) for v in out.values())
    assert out["seam_jump_mm"] == pytest.approx(out["gt_seam_jump_mm"])  # a constant offset


def test_compute_all_rejects_bad_input() -> None:
    _, joints = _walk()
    with pytest.raises(ValueError, match="together"):
        metrics.compute_all(pred_joints=joints)
    with pytest.raises(ValueError, match=r"pred.*\(T, 22, 3\)"):
        metrics.compute_all(pred_joints=joints[:, :21], gt_joints=joints[:, :21])
    with pytest.raises(ValueError, match="differ"):
        metrics.compute_all(pred_joints=joints[:10], gt_joints=joints[:11])
    bad = joints.copy()
    bad[3, 3, 0] = np.nan
    with pytest.raises(ValueError, match="gt: contains non-finite"):
        metrics.compute_all(pred_joints=joints, gt_joints=bad)
    with pytest.raises(ValueError, match="at least 4 frames"):
        metrics.compute_all(pred_joints=joints[:3], gt_joints=joints[:3])


def test_compute_per_file_keeps_files_apart() -> None:
    _, a = _walk(30, seed=1)
    _, b = _walk(20, seed=2)
    b = b + np.array([10.0, 0.0, 0.0])  # far away: a velocity across the boundary would explode
    gt = np.concatenate([a, b])
    pred = gt.copy()
    pred[30:, 20, 0] += 0.010  # the second file's left wrist is 10 mm off
    file_id = np.r_[np.zeros(30, int), np.ones(20, int)]
    out = metrics.compute_per_file(file_id, pred_joints=pred, gt_joints=gt)
    assert out["mpjpe_mm"] == pytest.approx((0 * 30 + (10.0 / 22) * 20) / 50)
    expected_jitter = (metrics.jitter_m_s3(a, FPS) * 30 + metrics.jitter_m_s3(b, FPS) * 20) / 50
    assert out["gt_jitter_m_s3"] == pytest.approx(expected_jitter)
    with pytest.raises(ValueError, match="contiguous"):
        metrics.compute_per_file(np.r_[file_id[5:], 0, 0, 0, 0, 0], pred_joints=pred, gt_joints=gt)
