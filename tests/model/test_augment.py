"""The training augmentations (model.augment): exact identities of mirroring, scale, time
warping, and the tracker corruption's conventions (those of replay/convert.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model import rotations_np
from model.augment import (
    MIRROR_JOINTS,
    Augmentation,
    hold_dropped,
    interpolate_frames,
    mirror_error_bound,
    mirror_offsets,
    mirror_positions,
    mirror_rotations,
    scale_body,
    symmetrized_offsets,
    tracker_noise,
    warp_times,
)
from model.config import TrainConfig
from model.rotations import axis_angle_to_matrix, geodesic_angle, matrix_to_quat
from model.skeleton import JOINT_NAMES, PARENTS, load_body
from model.skeleton_torch import forward_kinematics

OFFSETS = torch.tensor(load_body().offsets, dtype=torch.float32)


def _pose(b: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    local = axis_angle_to_matrix(torch.randn(b, 22, 3, generator=g))
    return local, torch.randn(b, 3, generator=g)


def test_the_mirror_table_swaps_left_and_right() -> None:
    for j, k in enumerate(MIRROR_JOINTS):
        assert MIRROR_JOINTS[k] == j  # an involution
        name, other = JOINT_NAMES[j], JOINT_NAMES[k]
        assert other == name.replace("left", "@").replace("right", "left").replace("@", "right")
    assert sum(j != k for j, k in enumerate(MIRROR_JOINTS)) == 16


def test_mirroring_twice_is_the_identity() -> None:
    local, root = _pose()
    assert torch.allclose(mirror_rotations(mirror_rotations(local)), local, atol=1e-6)
    assert torch.equal(mirror_positions(mirror_positions(root)), root)
    # A mirrored rotation is still a rotation.
    det = torch.linalg.det(mirror_rotations(local))
    assert torch.allclose(det, torch.ones_like(det), atol=1e-5)


def _fk_gap(offsets: torch.Tensor) -> torch.Tensor:
    """Per pose and joint: |FK(mirrored pose) − reflected FK of the pose, joints swapped|."""
    local, root = _pose(64, seed=1)
    _, joints = forward_kinematics(local, root, offsets)
    _, mirrored = forward_kinematics(mirror_rotations(local), mirror_positions(root), offsets)
    return (mirrored - mirror_positions(joints[:, list(MIRROR_JOINTS)])).norm(dim=-1)


def test_fk_of_a_mirrored_pose_is_the_reflected_fk_on_a_symmetric_skeleton() -> None:
    sym = symmetrized_offsets(OFFSETS)
    assert torch.allclose(mirror_offsets(sym), sym, atol=1e-7)
    assert _fk_gap(sym).max() < 1e-5


def test_on_the_real_skeleton_the_gap_is_within_the_asymmetry_bound() -> None:
    gap, bound = _fk_gap(OFFSETS), mirror_error_bound(OFFSETS)
    assert bool((gap <= bound + 1e-5).all())
    # SMPL's rest offsets are only nearly symmetric (the spine's too: up to 5 mm of x per bone),
    # so there is a real gap; on these random, extreme poses up to 3.6 cm at a wrist, where the
    # bound is 4.7 cm.
    assert gap.max() > 1e-3
    assert bound.max() < 0.05
    assert bound[0] == 0 and all(bound[j] >= bound[PARENTS[j]] for j in range(1, 22))


def test_scaled_body_is_fk_with_scaled_offsets_and_root() -> None:
    local, root = _pose(4)
    s = torch.tensor([0.85, 1.0, 1.1, 1.15])
    _, joints = forward_kinematics(local, root, OFFSETS)
    for i in range(4):
        _, expected = forward_kinematics(local[i], root[i] * s[i], OFFSETS * s[i])
        assert torch.allclose(scale_body(joints, s)[i], expected, atol=1e-6)


def test_warp_times_play_the_clip_at_the_speed_and_stay_inside_it() -> None:
    first, real, length = (
        np.array([0, 10, 90, 0]),
        np.array([16, 16, 16, 8]),
        np.array([100] * 3 + [8]),
    )
    t = warp_times(first, real, length, 16, np.array([1.0, 0.8, 1.25, 1.25]))
    assert np.array_equal(t[0], np.arange(16))  # speed 1: the frames themselves
    assert np.allclose(np.diff(t[1]), 0.8) and t[1, 0] == 10
    # Would run past the end: moved back so that its last frame is the clip's last.
    assert np.allclose(np.diff(t[2]), 1.25) and t[2, -1] == pytest.approx(99)
    # A padded short clip cannot go faster: capped at 1, its padding repeats the first frame.
    assert np.array_equal(t[3], np.r_[np.zeros(8), np.arange(8)])
    assert (t >= 0).all() and (t <= (length - 1)[:, None]).all()


def test_interpolation_slerps_rotations_and_lerps_roots() -> None:
    axis = torch.tensor([0.0, 1.0, 0.0])
    r0 = axis_angle_to_matrix(0.2 * axis)[None, None]
    r1 = axis_angle_to_matrix(1.0 * axis)[None, None]
    p0, p1 = torch.zeros(1, 3), torch.tensor([[1.0, 2.0, 3.0]])
    q0, q1 = matrix_to_quat(r0), matrix_to_quat(r1)
    rot, root = interpolate_frames(q0, q1, p0, p1, torch.tensor([0.25]))
    assert torch.allclose(rot, axis_angle_to_matrix(0.4 * axis)[None, None], atol=1e-6)
    assert torch.allclose(root, torch.tensor([[0.25, 0.5, 0.75]]))
    ends = interpolate_frames(q0, q1, p0, p1, torch.tensor([0.0]))[0]
    assert torch.allclose(ends, r0, atol=1e-6)


def test_tracker_noise_follows_the_recording_converter() -> None:
    local, _ = _pose(1)
    rot, pos = local[0, :3], torch.zeros(3, 3)
    noisy_rot, noisy_pos = tracker_noise(rot, pos, np.random.default_rng(3), 0.01, 5.0)
    # The converter's draws in its order: positions, then axis-angle, applied as q · exp(a).
    rng = np.random.default_rng(3)
    expected_pos = rng.normal(scale=0.01, size=(3, 3))
    aa = rng.normal(scale=math.radians(5.0), size=(3, 3))
    q = rotations_np.quat_mul(matrix_to_quat(rot).numpy(), rotations_np.axis_angle_to_quat(aa))
    assert np.allclose(noisy_pos.numpy(), expected_pos, atol=1e-7)
    assert np.allclose(
        np.abs((matrix_to_quat(noisy_rot).numpy() * q).sum(-1)), 1.0, atol=1e-6
    )  # the same rotation (q and −q)
    # Its size: 5° per axis gives a mean angle of 5° · sqrt(8/π) (a Maxwell distribution).
    many = torch.eye(3).expand(20000, 3, 3)
    r, _ = tracker_noise(many, torch.zeros(20000, 3), np.random.default_rng(0), 0.0, 5.0)
    mean_deg = math.degrees(float(geodesic_angle(many, r).mean()))
    assert mean_deg == pytest.approx(5.0 * math.sqrt(8 / math.pi), rel=0.03)


def test_a_dropped_sample_holds_the_last_kept_one() -> None:
    n = 6
    pos = torch.arange(n, dtype=torch.float32).reshape(1, n, 1, 1).expand(1, n, 2, 3).clone()
    rot = axis_angle_to_matrix(pos * 0.1)
    keep = torch.tensor([[[False, True], [True, False], [False, False], [True, True],
                          [False, True], [True, False]]])  # fmt: skip
    held_rot, held_pos = hold_dropped(rot, pos, keep)
    # Tracker 0 is lost at frames 0 (kept: nothing before it), 2 and 4; tracker 1 at 1, 2, 5.
    assert held_pos[0, :, 0, 0].tolist() == [0, 1, 1, 3, 3, 5]
    assert held_pos[0, :, 1, 0].tolist() == [0, 0, 0, 3, 4, 4]
    assert torch.equal(held_rot[0, 2, 1], rot[0, 0, 1])


def test_augmentation_draws_nothing_when_off_and_checks_its_ranges() -> None:
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    off = Augmentation()
    assert not off.active and off.draw(rng, 8).scale is None
    assert rng.bit_generator.state == state
    on = Augmentation(mirror=0.5, scale=(0.85, 1.15), speed=(0.8, 1.25))
    d = on.draw(rng, 1000)
    assert d.mirror is not None and 0.4 < d.mirror.mean() < 0.6
    assert d.scale is not None and d.scale.min() >= 0.85 and d.scale.max() <= 1.15
    assert d.speed is not None and d.speed.min() >= 0.8 and d.speed.max() <= 1.25
    assert abs(float(np.log(d.speed).mean())) < 0.02  # log-uniform: ×0.8 as likely as ×1.25
    tc = TrainConfig(mirror=0.5, body_scale_min=0.9, speed_max=1.2, tracker_dropout=0.1)
    aug = Augmentation.from_train(tc)
    assert aug.scale == (0.9, 1.0) and aug.speed == (1.0, 1.2) and aug.trackers
    for bad in (dict(mirror=1.5), dict(scale=(1.1, 0.9)), dict(speed=(0.0, 1.0)),
                dict(dropout=1.0), dict(rot_noise_deg=-1.0)):  # fmt: skip
        with pytest.raises(ValueError):
            Augmentation(**bad)
