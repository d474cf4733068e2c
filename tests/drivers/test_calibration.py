"""Calibration: recovers floor, height, rotation and lever-arm offsets of a synthetic user."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import TRACKED_ROLES, Role, TrackerSample
from drivers.calibration import (
    EYE_HEIGHT_RATIO,
    ROLE_JOINT,
    Calibration,
    calibrate,
    calibration_pose,
    rest_stature,
)
from model import rotations_np as rot
from model.skeleton import load_body


def yaw(deg: float) -> np.ndarray:
    return rot.axis_angle_to_matrix(np.array([0.0, math.radians(deg), 0.0]))


def random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def user_joints(pose: str, height: float, floor: float, heading: float, at: np.ndarray):
    """World poses (matrices, positions) of joints 15/20/21 of a user standing on the floor."""
    g_rot, g_pos = calibration_pose(pose)  # type: ignore[arg-type]
    rest = load_body("neutral").rest_joints
    floor_rest = min(rest[10, 1], rest[11, 1]) - 0.055
    scale = height / rest_stature()
    r = yaw(heading)
    out = {}
    for role, j in ROLE_JOINT.items():
        p = r @ ((g_pos[j] - [0.0, floor_rest, 0.0]) * scale) + [at[0], floor, at[1]]
        out[role] = (r @ g_rot[j], p)
    return out, r


def tracker_readings(joints, offsets, rng, n: int = 10, noise: float = 0.0):
    """What trackers read when joint = tracker ∘ offset: R_t = R_j R_off^T, p_t = p_j − R_t t."""
    samples = []
    for i in range(n):
        for role, (rj, pj) in joints.items():
            q_off, t_off = offsets[role]
            q_t = tracker_quat(rj, q_off)
            p_t = pj - rot.quat_rotate(q_t, t_off) + rng.normal(scale=noise, size=3)
            samples.append(TrackerSample(role, i * 10_000_000, p_t, q_t))
    return samples


def tracker_quat(joint_rot: np.ndarray, q_off: np.ndarray) -> np.ndarray:
    return rot.quat_mul(rot.matrix_to_quat(joint_rot), _inv(q_off))


def assumed_head(joints, body_rot, height: float, floor: float, q_off: np.ndarray):
    """The head offset that puts the headset where calibration assumes: 10 cm in front of the
    head joint, at eye level."""
    rj, pj = joints[Role.HEAD]
    headset = pj + 0.10 * body_rot[:, 2]
    headset[1] = floor + EYE_HEIGHT_RATIO * height
    return q_off, rot.quat_rotate(_inv(tracker_quat(rj, q_off)), pj - headset)


@settings(max_examples=25)
@given(
    seed=st.integers(0, 2**31),
    pose=st.sampled_from(["tpose", "apose"]),
    height=st.floats(1.45, 2.05),
    floor=st.floats(-1.5, 1.5),
    heading=st.floats(-180, 180),
    recenter=st.booleans(),
)
def test_recovers_offsets_so_apply_gives_the_joint_poses(
    seed: int, pose: str, height: float, floor: float, heading: float, recenter: bool
) -> None:
    rng = np.random.default_rng(seed)
    joints, body_rot = user_joints(pose, height, floor, heading, rng.uniform(-3, 3, size=2))
    offsets = {}
    for role in TRACKED_ROLES:
        offsets[role] = (random_quat(rng), rng.uniform(-0.12, 0.12, size=3))
    offsets[Role.HEAD] = assumed_head(joints, body_rot, height, floor, offsets[Role.HEAD][0])
    # Grips mirrored across the body's midplane (normal: the wrist-to-wrist line) keep the hand
    # trackers' direction that of the wrists, which is what the yaw estimate relies on.
    lateral = joints[Role.LEFT_HAND][1] - joints[Role.RIGHT_HAND][1]
    lateral[1] = 0.0
    d = lateral / np.linalg.norm(lateral)
    q_lt = tracker_quat(joints[Role.LEFT_HAND][0], offsets[Role.LEFT_HAND][0])
    left_world = rot.quat_rotate(q_lt, offsets[Role.LEFT_HAND][1])
    right_world = left_world - 2 * (left_world @ d) * d
    q_rt = tracker_quat(joints[Role.RIGHT_HAND][0], offsets[Role.RIGHT_HAND][0])
    offsets[Role.RIGHT_HAND] = (
        offsets[Role.RIGHT_HAND][0],
        rot.quat_rotate(_inv(q_rt), right_world),
    )

    capture = tracker_readings(joints, offsets, rng)
    cal = calibrate(capture, pose=pose, height_m=height, recenter=recenter)  # type: ignore[arg-type]
    assert cal.floor_y == pytest.approx(floor, abs=1e-9)
    for role in TRACKED_ROLES:
        got = cal.offsets[role]
        np.testing.assert_allclose(got.translation, offsets[role][1], atol=1e-7)
        assert _angle(got.rotation, offsets[role][0]) < 1e-6

    # A new pose: the user walked and turned. apply() must map trackers to the joints exactly.
    moved, _ = user_joints(pose, height, floor, heading + 40, rng.uniform(-3, 3, size=2))
    scene_r = rot.quat_to_matrix(cal.scene_rotation)
    for s in tracker_readings(moved, offsets, rng, n=1):
        out = cal.apply(s)
        rj, pj = moved[s.role]
        np.testing.assert_allclose(out.position, scene_r @ pj + cal.scene_translation, atol=1e-7)
        np.testing.assert_allclose(rot.quat_to_matrix(out.orientation), scene_r @ rj, atol=1e-7)
    if recenter:  # the user faces +Z in the scene: the scene rotation undoes the body's yaw
        np.testing.assert_allclose(scene_r @ body_rot, np.eye(3), atol=1e-9)
    else:  # only the floor moves, to y = 0
        np.testing.assert_allclose(scene_r, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cal.scene_translation, [0.0, -floor, 0.0], atol=1e-9)


def _inv(q: np.ndarray) -> np.ndarray:
    return np.array([-q[0], -q[1], -q[2], q[3]])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return 2 * math.acos(min(1.0, abs(float(a @ b))))


def test_height_from_head_when_only_the_floor_is_known() -> None:
    rng = np.random.default_rng(1)
    joints, _ = user_joints("tpose", 1.8, 0.3, 30.0, np.zeros(2))
    offsets = {r: (np.array([0.0, 0, 0, 1]), np.zeros(3)) for r in TRACKED_ROLES}
    cal = calibrate(tracker_readings(joints, offsets, rng), floor_y=0.3)
    head_y = joints[Role.HEAD][1][1]
    assert cal.user_height_m == pytest.approx((head_y - 0.3) / EYE_HEIGHT_RATIO)


def test_noise_gives_small_errors_and_motion_is_refused() -> None:
    rng = np.random.default_rng(2)
    joints, body_rot = user_joints("apose", 1.7, 0.0, 0.0, np.zeros(2))
    offsets = {r: (np.array([0.0, 0, 0, 1]), np.array([0.0, 0.0, 0.05])) for r in TRACKED_ROLES}
    offsets[Role.HEAD] = assumed_head(joints, body_rot, 1.7, 0.0, np.array([0.0, 0, 0, 1]))
    capture = tracker_readings(joints, offsets, rng, n=200, noise=0.002)
    cal = calibrate(capture, pose="apose", height_m=1.7, floor_y=0.0)
    for role in (Role.LEFT_HAND, Role.RIGHT_HAND):
        assert np.abs(cal.offsets[role].translation - [0, 0, 0.05]).max() < 0.01
    with pytest.raises(ValueError, match=r"moved \d+ cm"):
        calibrate(tracker_readings(joints, offsets, rng, noise=0.1), height_m=1.7)


def test_bad_captures_are_clear_errors() -> None:
    rng = np.random.default_rng(3)
    joints, _ = user_joints("tpose", 1.7, 0.0, 0.0, np.zeros(2))
    offsets = {r: (np.array([0.0, 0, 0, 1]), np.zeros(3)) for r in TRACKED_ROLES}
    capture = tracker_readings(joints, offsets, rng)
    with pytest.raises(ValueError, match="left_hand"):
        calibrate([s for s in capture if s.role != Role.LEFT_HAND])
    with pytest.raises(ValueError, match="implausible"):
        calibrate(capture, floor_y=5.0)
    with pytest.raises(ValueError, match="unknown calibration pose"):
        calibrate(capture, pose="ypose")  # type: ignore[arg-type]


def test_identity_and_json_round_trip() -> None:
    s = TrackerSample(Role.HEAD, 1, np.array([0.1, 1.6, 0.2]), np.array([0.0, 0.6, 0.0, 0.8]))
    out = Calibration.identity().apply(s)
    np.testing.assert_allclose(out.position, s.position)
    np.testing.assert_allclose(out.orientation, s.orientation)
    joints, _ = user_joints("tpose", 1.7, 0.1, 10.0, np.zeros(2))
    offsets = {r: (np.array([0.0, 0, 0, 1]), np.array([0.0, 0.02, 0.0])) for r in TRACKED_ROLES}
    cal = calibrate(tracker_readings(joints, offsets, np.random.default_rng(0)), height_m=1.7)
    back = Calibration.from_json(cal.to_json())
    assert back.dumps() == cal.dumps()
    np.testing.assert_array_equal(back.apply(s).position, cal.apply(s).position)
    with pytest.raises(ValueError, match=r"offsets\.head\.rotation"):
        bad = cal.to_json()
        bad["offsets"]["head"]["rotation"] = [1, 2]
        Calibration.from_json(bad)
    with pytest.raises(ValueError, match="missing key 'floor_y'"):
        Calibration.from_json({"user_height_m": 1.7})
