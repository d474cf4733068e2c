"""Tracker features, window normalisation and windowing (model/signals.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model import rotations as rot
from model.signals import (
    FEATURE_DIM,
    TRACKER_JOINTS,
    WindowFrame,
    denormalize_positions,
    normalize_positions,
    normalize_window,
    sliding_windows,
    tracker_features,
    tracker_features_np,
    trackers_from_fk,
    window_starts,
)
from model.skeleton import load_body
from model.skeleton_torch import forward_kinematics


def _rot_x(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)


def _random_rotations(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return rot.quat_to_matrix(torch.randn(*shape, 4, generator=g, dtype=torch.float64))


def test_constants() -> None:
    assert TRACKER_JOINTS == (15, 20, 21)
    assert FEATURE_DIM == 54


def test_feature_layout_on_hand_built_trackers() -> None:
    # Tracker 0 turns 0.1 rad about X per frame and moves +0.02 m in x per frame; tracker 1 is at
    # rest; tracker 2 falls 0.01 m per frame. At 30 Hz: 0.6 m/s and -0.3 m/s.
    t_frames = 3
    rots = torch.eye(3, dtype=torch.float64).repeat(t_frames, 3, 1, 1)
    pos = torch.zeros(t_frames, 3, 3, dtype=torch.float64)
    for t in range(t_frames):
        rots[t, 0] = _rot_x(0.1 * t)
        pos[t, 0] = torch.tensor([0.02 * t, 1.6, 0.0], dtype=torch.float64)
        pos[t, 1] = torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64)
        pos[t, 2] = torch.tensor([-0.3, 1.0 - 0.01 * t, 0.2], dtype=torch.float64)
    feat = tracker_features(rots, pos, fps=30.0)
    assert feat.shape == (t_frames, 54)

    c, s = math.cos(0.2), math.sin(0.2)
    f0 = feat[2, 0:18]  # tracker 0 at frame 2
    # Global rotation 6D: first two columns of R_x(0.2).
    torch.testing.assert_close(f0[0:6], torch.tensor([1.0, 0, 0, 0, c, s], dtype=torch.float64))
    # Rotation velocity R_x(0.1)^T R_x(0.2) = R_x(0.1).
    c1, s1 = math.cos(0.1), math.sin(0.1)
    torch.testing.assert_close(f0[6:12], torch.tensor([1.0, 0, 0, 0, c1, s1], dtype=torch.float64))
    torch.testing.assert_close(f0[12:15], torch.tensor([0.04, 1.6, 0.0], dtype=torch.float64))
    torch.testing.assert_close(f0[15:18], torch.tensor([0.6, 0.0, 0.0], dtype=torch.float64))

    f1 = feat[2, 18:36]  # tracker 1: at rest, identity everywhere, zero velocity
    identity6 = torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=torch.float64)
    torch.testing.assert_close(f1[0:6], identity6)
    torch.testing.assert_close(f1[6:12], identity6)
    torch.testing.assert_close(f1[12:15], pos[2, 1])
    torch.testing.assert_close(f1[15:18], torch.zeros(3, dtype=torch.float64))

    f2 = feat[1, 36:54]  # tracker 2 at frame 1
    torch.testing.assert_close(f2[15:18], torch.tensor([0.0, -0.3, 0.0], dtype=torch.float64))

    # Frame 0: rotation velocity is the identity and linear velocity zero, for every tracker.
    for k in range(3):
        torch.testing.assert_close(feat[0, 18 * k + 6 : 18 * k + 12], identity6)
        torch.testing.assert_close(feat[0, 18 * k + 15 : 18 * k + 18], torch.zeros(3).double())


def test_features_batch_shape_and_numpy_wrapper() -> None:
    rots = _random_rotations((2, 4, 5, 3), seed=1)
    pos = torch.randn(2, 4, 5, 3, 3, dtype=torch.float64)
    feat = tracker_features(rots, pos, fps=60.0)
    assert feat.shape == (2, 4, 5, 54)
    # Each batch element is computed independently.
    torch.testing.assert_close(feat[1, 3], tracker_features(rots[1, 3], pos[1, 3], fps=60.0))
    np.testing.assert_allclose(tracker_features_np(rots.numpy(), pos.numpy(), 60.0), feat.numpy())


def test_features_reject_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="disagree"):
        tracker_features(torch.eye(3).repeat(4, 3, 1, 1), torch.zeros(4, 2, 3))


def test_gradient_flows_through_features() -> None:
    quat = torch.randn(4, 3, 4, dtype=torch.float64, requires_grad=True)
    pos = torch.randn(4, 3, 3, dtype=torch.float64, requires_grad=True)

    def f(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        return tracker_features(rot.quat_to_matrix(q), p)

    assert torch.autograd.gradcheck(f, (quat, pos))
    f(quat, pos).pow(2).sum().backward()
    assert quat.grad is not None and pos.grad is not None
    assert quat.grad.abs().sum() > 0 and pos.grad.abs().sum() > 0


def test_trackers_from_fk_selects_head_and_wrists() -> None:
    body = load_body("neutral")
    local = _random_rotations((2, 6, 22), seed=3)
    g_rot, joints = forward_kinematics(
        local, torch.zeros(2, 6, 3, dtype=torch.float64), torch.from_numpy(body.offsets)
    )
    t_rot, t_pos = trackers_from_fk(g_rot, joints)
    assert t_rot.shape == (2, 6, 3, 3, 3) and t_pos.shape == (2, 6, 3, 3)
    for k, j in enumerate((15, 20, 21)):
        torch.testing.assert_close(t_rot[..., k, :, :], g_rot[..., j, :, :])
        torch.testing.assert_close(t_pos[..., k, :], joints[..., j, :])


def test_normalize_window_moves_head_to_origin() -> None:
    rots = _random_rotations((5, 3), seed=4)
    pos = torch.randn(5, 3, 3, dtype=torch.float64)
    pos[0, 0] = torch.tensor([2.0, 1.7, -3.0], dtype=torch.float64)
    rot_n, pos_n, frame = normalize_window(rots, pos)
    torch.testing.assert_close(frame.origin, torch.tensor([2.0, 0.0, -3.0], dtype=torch.float64))
    torch.testing.assert_close(pos_n[0, 0], torch.tensor([0.0, 1.7, 0.0], dtype=torch.float64))
    torch.testing.assert_close(pos_n[3, 2] - pos_n[1, 1], pos[3, 2] - pos[1, 1])
    torch.testing.assert_close(rot_n, rots)


def test_normalize_window_measures_heights_from_the_floor() -> None:
    rots = _random_rotations((4, 3), seed=5)
    pos = torch.randn(4, 3, 3, dtype=torch.float64)
    _, base, _ = normalize_window(rots, pos)
    _, lifted, frame = normalize_window(rots, pos + torch.tensor([0.0, 0.3, 0.0]), floor=0.3)
    assert float(frame.origin[1]) == pytest.approx(0.3)
    torch.testing.assert_close(lifted, base)
    torch.testing.assert_close(denormalize_positions(lifted, frame)[..., 1], pos[..., 1] + 0.3)


@given(seed=st.integers(0, 10_000))
def test_normalize_denormalize_round_trip(seed: int) -> None:
    rots = _random_rotations((2, 7, 3), seed=seed)
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(2, 7, 3, 3, generator=g, dtype=torch.float64) * 3
    rot_n, pos_n, frame = normalize_window(rots, pos)
    assert frame.origin.shape == (2, 3)
    torch.testing.assert_close(denormalize_positions(pos_n, frame), pos)
    torch.testing.assert_close(rot_n, rots)  # rotations are the same in both frames
    # Root translation (..., T, 3) broadcasts too.
    torch.testing.assert_close(denormalize_positions(pos_n[:, :, 0], frame), pos[:, :, 0])
    # The forward map agrees with normalize_window, for any points (e.g. a scene crop).
    torch.testing.assert_close(normalize_positions(pos, frame), pos_n)
    cloud = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
    back = denormalize_positions(normalize_positions(cloud, frame), frame)
    torch.testing.assert_close(back, cloud)


def test_denormalize_rejects_too_few_dims() -> None:
    frame = WindowFrame(origin=torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match="batch dims"):
        denormalize_positions(torch.zeros(2, 3), frame)


def test_window_starts_counts() -> None:
    assert window_starts(119) == []
    assert window_starts(120) == [0]
    assert window_starts(240, 120, 30) == [0, 30, 60, 90, 120]
    # 250 frames: regular starts end at 120 (covering 0..239); the tail window starts at 130.
    assert window_starts(250, 120, 30) == [0, 30, 60, 90, 120, 130]
    assert window_starts(250, 120, 30, cover_tail=False) == [0, 30, 60, 90, 120]
    assert window_starts(300, 120, 120) == [0, 120, 180]
    with pytest.raises(ValueError):
        window_starts(300, 120, 0)


@given(
    num=st.integers(0, 400), n=st.integers(1, 130), stride=st.integers(1, 130), tail=st.booleans()
)
def test_window_starts_properties(num: int, n: int, stride: int, tail: bool) -> None:
    starts = window_starts(num, n, stride, cover_tail=tail)
    if num < n:
        assert starts == []
        return
    assert starts[0] == 0 and all(s + n <= num for s in starts)
    assert starts == sorted(set(starts))
    if tail:
        assert starts[-1] + n == num  # the last frame is covered
    else:
        assert len(starts) == (num - n) // stride + 1


def test_sliding_windows_views_and_tail_copy() -> None:
    data = np.arange(250 * 2, dtype=np.float32).reshape(250, 2)
    regular = sliding_windows(data, 120, 30, cover_tail=False)
    assert regular.shape == (5, 120, 2)
    assert np.shares_memory(regular, data)
    np.testing.assert_array_equal(regular[2], data[60:180])

    covered = sliding_windows(data, 120, 30)
    assert covered.shape == (6, 120, 2)
    np.testing.assert_array_equal(covered[-1], data[130:250])
    np.testing.assert_array_equal(covered[4], data[120:240])

    exact = sliding_windows(data[:240], 120, 30)
    assert exact.shape == (5, 120, 2) and np.shares_memory(exact, data)
    assert sliding_windows(data[:50], 120, 30).shape == (0, 120, 2)
