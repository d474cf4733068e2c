"""Resampling: exact on integer ratios, slerp midpoints, any rate pair."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from model import rotations_np as rot
from model.data.clip import SmplClip
from model.data.mocap import MocapClip
from model.data.resample import (
    resample_clip,
    resample_linear,
    resample_mocap,
    resample_quat,
    sample_positions,
)
from model.skeleton import load_body


def random_clip(frames: int, fps: float, seed: int = 0) -> SmplClip:
    rng = np.random.default_rng(seed)
    quat = rot.quat_normalize(rng.normal(size=(frames, 22, 4)))
    return SmplClip(quat, rng.normal(size=(frames, 3)), load_body().offsets, fps, "r")


def test_120_to_30_keeps_every_fourth_frame_exactly() -> None:
    clip = random_clip(343, 120.0)
    out = resample_clip(clip, 30.0)
    assert out.num_frames == 86 and out.fps == 30.0
    np.testing.assert_array_equal(out.local_quat, clip.local_quat[::4])
    np.testing.assert_array_equal(out.root_translation, clip.root_translation[::4])
    assert out.meta["source_fps"] == "120"


def test_same_rate_is_unchanged() -> None:
    clip = random_clip(10, 30.0)
    assert resample_clip(clip, 30.0) is clip


def test_slerp_midpoint_halves_the_rotation() -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    q = rot.axis_angle_to_quat(np.stack([axis * 0.0, axis * 1.2]))[:, None]  # (2, 1, 4)
    mid = resample_quat(q, 1.0, 2.0)
    assert mid.shape == (3, 1, 4)
    np.testing.assert_allclose(rot.quat_to_axis_angle(mid[1, 0]), axis * 0.6, atol=1e-12)
    np.testing.assert_array_equal(mid[[0, 2]], q)


def test_slerp_takes_the_short_way_round() -> None:
    a = rot.axis_angle_to_quat(np.array([0.0, 0.0, 0.1]))
    b = -rot.axis_angle_to_quat(np.array([0.0, 0.0, 0.3]))  # same rotation, opposite sign
    mid = resample_quat(np.stack([a, b]), 1.0, 2.0)[1]
    assert np.degrees(rot.geodesic_angle(rot.quat_to_matrix(mid), np.eye(3))) == pytest.approx(
        np.degrees(0.2)
    )


@given(
    fps=st.sampled_from([24.0, 25.0, 29.97, 50.0, 60.0, 100.0, 120.0, 240.0]),
    target=st.sampled_from([10.0, 30.0, 60.0]),
    frames=st.integers(1, 400),
)
def test_any_rates_follow_uniform_motion(fps: float, target: float, frames: int) -> None:
    """Constant velocity and constant angular velocity about one axis are reproduced exactly."""
    t = np.arange(frames) / fps
    x = np.stack([2.0 * t + 1.0, -t, 0.5 * t], -1)
    axis = np.array([0.0, 0.6, 0.8])
    q = rot.axis_angle_to_quat((0.7 * t)[:, None] * axis)
    out_x = resample_linear(x, fps, target)
    out_q = resample_quat(q, fps, target)
    n = out_x.shape[0]
    assert n == int(np.floor((frames - 1) * target / fps + 1e-9)) + 1
    assert (n - 1) / target <= t[-1] + 1e-9  # no extrapolation past the last frame
    tk = np.arange(n) / target
    np.testing.assert_allclose(out_x, np.stack([2.0 * tk + 1.0, -tk, 0.5 * tk], -1), atol=1e-9)
    expected = rot.quat_to_matrix(rot.axis_angle_to_quat((0.7 * tk)[:, None] * axis))
    assert np.abs(rot.geodesic_angle(rot.quat_to_matrix(out_q), expected)).max() < 1e-7


def test_sample_positions_rejects_bad_rates() -> None:
    with pytest.raises(ValueError, match="positive"):
        sample_positions(10, 0.0, 30.0)
    with pytest.raises(ValueError, match="empty"):
        sample_positions(0, 120.0, 30.0)


def test_mocap_source_resampled_in_world_space() -> None:
    rng = np.random.default_rng(3)
    t, j = 9, 4
    rotations = rot.quat_to_matrix(rot.quat_normalize(rng.normal(size=(t, j, 4))))
    clip = MocapClip(
        "m", [f"j{i}" for i in range(j)], [-1, 0, 1, 2], np.zeros((j, 3)),
        rng.normal(size=(t, j, 3)), rotations, 120.0, "bvh", "m",
    )  # fmt: skip
    out = resample_mocap(clip, 30.0)
    assert (out.num_frames, out.fps, out.meta["source_fps"]) == (3, 30.0, "120")
    np.testing.assert_array_equal(out.global_positions, clip.global_positions[::4])
    np.testing.assert_allclose(out.global_rotations, rotations[::4], atol=1e-12)
    half = resample_mocap(clip, 240.0)  # midpoints between source frames
    np.testing.assert_allclose(
        half.global_positions[1], clip.global_positions[:2].mean(0), atol=1e-12
    )
    gap = rot.geodesic_angle(rotations[0], rotations[1])
    np.testing.assert_allclose(rot.geodesic_angle(rotations[0], half.global_rotations[1]), gap / 2)
