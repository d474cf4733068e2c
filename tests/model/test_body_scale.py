"""Body size: moving positions to the model's size and back, the online estimate, the sampler
drawing the ×S skeleton, and the evaluation's scaled ground truth."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model.body_scale import (
    PROVISIONAL_STEP,
    BodyScale,
    StatureEstimator,
    rest_head_height,
    to_model_space,
    to_world_space,
)
from model.evaluate import GroundTruth, calibrated_scale, scaled, told_body
from model.s2fusion import S2Fusion
from model.sampler import StreamingSampler, run_offline, sample_batch
from model.scene import Scene
from model.skeleton import HEAD
from tests.model.model_helpers import STATIC_POS, STATIC_QUAT, one_thread, tiny_config  # noqa: F401


def _walk(t: int, s: float = 1.0, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Trackers walking forward with a head bob, of a body S times the static one's size."""
    pos = np.tile(STATIC_POS, (t, 1, 1)).astype(np.float64)
    pos[:, :, 2] += np.arange(t)[:, None] / 30.0
    pos[:, 0, 1] += 0.02 * np.sin(np.arange(t) / 3.0)
    pos[..., 1] += floor
    f = np.array([0.0, floor, 0.0])
    return (f + s * (pos - f)).astype(np.float32), np.tile(STATIC_QUAT, (t, 1, 1))


def _floor(y: float) -> Scene:
    rng = np.random.default_rng(0)
    xz = rng.uniform(-3, 3, (4000, 2))
    pts = np.column_stack([xz[:, 0], np.full(4000, y), xz[:, 1]]).astype(np.float32)
    return Scene(points=pts, floor_height=y)


@pytest.fixture(scope="module")
def model() -> S2Fusion:
    """No scene feature: the same tracker inputs give the same rotations (a crop around the
    scaled body would draw other points); no hand alignment: its reach margin is in metres."""
    torch.manual_seed(0)
    run = tiny_config(use_scene=False, align_hands=False)
    return S2Fusion(run.model, run.sampler).eval()


def test_model_space_is_a_scaling_about_the_floor_and_its_inverse() -> None:
    p = np.random.default_rng(0).normal(size=(5, 3, 3))
    m = to_model_space(p, 1.1, 0.3)
    np.testing.assert_allclose(m, (p - [0, 0.3, 0]) / 1.1 + [0, 0.3, 0])
    np.testing.assert_allclose(to_world_space(m, 1.1, 0.3), p)
    assert to_model_space(p, 1.0, 0.3) is p  # S = 1: bit for bit


def test_body_scale_refuses_impossible_sizes() -> None:
    with pytest.raises(ValueError, match="outside"):
        BodyScale(2.0, "create")
    assert BodyScale(0.9, "create").to_json() == {"scale": 0.9, "source": "create"}


def test_the_estimate_reads_the_standing_head_and_freezes() -> None:
    est = StatureEstimator(30.0, frames=30)
    h = 1.1 * est.reference
    for k in range(20):  # moving down fast: never standing
        assert est.add(h - 0.02 * k) is None
    values, frozen = [], []
    for k in range(45):
        values.append(est.add(h + 0.001 * math.sin(k)))
        frozen.append(est.frozen)
    assert values[4] is None  # the head must have been still over a whole span first
    provisional = values[frozen.index(False, 5)]
    assert provisional == pytest.approx(1.1)  # from the first standing frame, in 1 % steps
    assert round(provisional / PROVISIONAL_STEP) * PROVISIONAL_STEP == pytest.approx(provisional)
    assert frozen.index(True) == 5 + 29  # after 30 standing frames
    assert values[-1] == pytest.approx(1.1, abs=0.002)
    assert est.add(0.5 * h) == values[-1]  # a crouch later changes nothing


def test_tracker_noise_alone_does_not_hide_a_standing_user() -> None:
    est = StatureEstimator(30.0, frames=30)
    noise = np.random.default_rng(0).normal(scale=0.01, size=90)  # 1 cm per sample
    for n in noise:
        est.add(0.95 * est.reference + float(n))
    assert est.frozen and est.value == pytest.approx(0.95, abs=0.03)


def test_a_crouch_does_not_lower_the_estimate_much() -> None:
    est = StatureEstimator(30.0, frames=30)
    for k in range(120):  # stands for 0.5 s, crouches for 0.5 s, ...
        est.add(est.reference if (k // 15) % 2 == 0 else 0.75 * est.reference)
    assert est.frozen and est.value == pytest.approx(1.0, abs=0.01)


def test_sampler_told_s_sees_the_model_sized_body_and_draws_the_s_skeleton(model: S2Fusion) -> None:
    s, floor = 1.12, 0.2
    scene = _floor(floor)
    pos1, quat = _walk(20, 1.0, floor)
    pos_s, _ = _walk(20, s, floor)
    base = run_offline(model, pos1, quat, scene, seed=0)
    sampler = StreamingSampler(model, scene, seed=0, body=BodyScale(s, "create"))
    frames = [f for t in range(20) for f in sampler.push(pos_s[t], quat[t])] + sampler.flush()
    local = np.stack([f.local_rot for f in frames])
    joints = np.stack([f.joints for f in frames])
    np.testing.assert_allclose(local, base.local_rot, atol=2e-5)  # same rotations
    f = np.array([0, floor, 0])
    np.testing.assert_allclose(joints, f + s * (base.joints - f), atol=2e-4)  # ×S about the floor
    np.testing.assert_allclose(joints[:, HEAD], pos_s[:, 0], atol=1e-5)  # placed by the head
    assert all(fr.body_scale == s for fr in frames)


def test_sampler_estimates_the_size_online(model: S2Fusion) -> None:
    s = 0.9
    pos, quat = _walk(80, s)
    pos[:, 0, 1] = s * STATIC_POS[0, 1]  # stand still (the head does not bob)
    est = StatureEstimator(30.0, frames=30)
    sampler = StreamingSampler(model, _floor(0.0), seed=0, body=est)
    assert sampler.body == BodyScale(1.0, "estimating")  # nothing seen yet
    scales = []
    for t in range(80):
        scales += [fr.body_scale for fr in sampler.push(pos[t], quat[t])]
    expect = s * STATIC_POS[0, 1] / est.reference
    assert sampler.body.source == "estimated"
    assert sampler.body.value == pytest.approx(expect)
    assert scales[0] == 1.0 and scales[-1] == pytest.approx(expect)


def test_frames_drawn_for_another_size_are_not_kept(model: S2Fusion) -> None:
    pos, quat = _walk(40, 0.9)
    pos[:, 0, 1] = 0.9 * STATIC_POS[0, 1]
    sampler = StreamingSampler(model, _floor(0.0), seed=0, stride=1, body=StatureEstimator())
    known_after_change = []
    for t in range(40):
        before = sampler.body.value
        sampler.add(pos[t], quat[t])
        req = sampler.prepare()
        assert req is not None and req.known_mask is not None
        if sampler.body.value != before:
            known_after_change.append(bool(req.known_mask.any()))
        sampler.finish(req, sample_batch(model, [req])[0])
    assert known_after_change and not any(known_after_change)  # each change: nothing kept


def test_aligned_hands_reach_their_trackers_on_the_s_skeleton(model: S2Fusion) -> None:
    aligned = S2Fusion(model.cfg, dataclasses.replace(model.sampling, align_hands=True))
    aligned.load_state_dict(model.state_dict())
    error = {}
    for s in (1.0, 0.9):
        pos, quat = _walk(12, s)
        sampler = StreamingSampler(aligned.eval(), seed=0, body=BodyScale(s, "create"))
        frames = [f for t in range(12) for f in sampler.push(pos[t], quat[t])] + sampler.flush()
        wrists = np.stack([f.joints[[20, 21]] for f in frames])
        error[s] = np.linalg.norm(wrists - pos[:, 1:], axis=-1)
    assert (error[1.0] < 1e-4).any()  # some frames within reach: the check means something
    np.testing.assert_allclose(error[0.9], 0.9 * error[1.0], atol=2e-4)


def test_scaled_ground_truth_keeps_rotations_and_feet_on_the_floor() -> None:
    rng = np.random.default_rng(1)
    joints = rng.normal(size=(4, 22, 3))
    joints[..., 1] = np.abs(joints[..., 1]) + 0.1
    gt = GroundTruth("x", joints, np.tile(np.eye(3), (4, 22, 1, 1)), joints[:, [15, 20, 21]],
                     np.zeros((4, 3, 4)))  # fmt: skip
    big = scaled(gt, 1.12, 0.1)
    np.testing.assert_allclose(big.joints[..., 1] - 0.1, 1.12 * (joints[..., 1] - 0.1))
    np.testing.assert_allclose(big.tracker_pos, big.joints[:, [15, 20, 21]])
    assert big.local_rot is gt.local_rot and scaled(gt, 1.0, 0.1) is gt


@pytest.mark.parametrize("s", [0.88, 1.0, 1.12])
def test_a_calibration_of_the_s_body_measures_s(s: float) -> None:
    assert calibrated_scale(s, seed=3) == pytest.approx(s, rel=0.01)


def test_told_body_names_the_choices() -> None:
    assert told_body("true", 1.1) == BodyScale(1.1, "create")
    assert told_body("none", 1.1) == BodyScale()
    assert isinstance(told_body("estimated", 1.1), StatureEstimator)
    with pytest.raises(ValueError, match="assume_scale"):
        told_body("guess", 1.1)  # type: ignore[arg-type]


def test_rest_head_height_is_the_smpl_head_above_the_floor() -> None:
    assert 1.5 < rest_head_height() < 1.6


def test_requests_carry_the_scale_for_the_publisher(model: S2Fusion) -> None:
    sampler = StreamingSampler(model, _floor(0.0), seed=0, body=BodyScale(0.95, "calibration"))
    pos, quat = _walk(1, 0.95)
    sampler.add(pos[0], quat[0])
    req = sampler.prepare()
    assert req is not None and req.body_scale == 0.95
    # The features are the model-sized body's: the head at 1/S of its height above the floor.
    plain = StreamingSampler(model, _floor(0.0), seed=0)
    plain.add(pos[0] / 0.95, quat[0])
    other = plain.prepare()
    assert other is not None
    torch.testing.assert_close(req.features, other.features, atol=1e-5, rtol=0)
