"""Streaming sampler: kept frames, window seams, seeds, cold start, scene cache, world placement,
and the public window steps (prepare / sample_batch / finish): a batched pass publishes what each
session publishes alone.

The seam test needs a model that has learned something: a tiny denoiser is trained (a few
seconds) on legs swinging with a random phase under static trackers, so only the frames already
published can tell the phase to the next window.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from model.baseline import Baseline
from model.batch import Batch
from model.config import tiny
from model.metrics import seam_jump_mm
from model.rotations import matrix_to_rot6d, rot6d_to_matrix
from model.s2fusion import S2Fusion
from model.sampler import PoseFrame, StreamingSampler, WindowRequest, run_offline, sample_batch
from model.scene import Scene
from model.skeleton import HEAD
from tests.model.model_helpers import (  # noqa: F401
    STATIC_POS,
    STATIC_QUAT,
    one_thread,
    static_features,
    swinging_legs,
    tiny_config,
)


@pytest.fixture(scope="module")
def trained() -> S2Fusion:
    torch.manual_seed(0)
    run = tiny_config(use_prior=False, use_pae=False, use_scene=False)
    cfg = run.model
    model = S2Fusion(cfg, dataclasses.replace(run.sampler, steps=5))
    n, b = cfg.window, 32
    feats = static_features(n).expand(b, -1, -1)
    opt = torch.optim.AdamW(model.part_parameters("denoiser"), 2e-3)
    for _ in range(300):
        motion = swinging_legs(torch.rand(b) * 2 * math.pi, n)
        zeros = torch.zeros(b, n, 22, 3)
        batch = Batch(feats, motion, zeros, zeros[..., 0, :], None, torch.ones(b, n, dtype=bool))
        loss, _ = model.loss("denoiser", batch, run.train)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def _rot6d(local_rot: np.ndarray) -> np.ndarray:
    return matrix_to_rot6d(torch.from_numpy(local_rot)).reshape(-1).numpy()


def _static(t: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(STATIC_POS, (t, 1, 1)), np.tile(STATIC_QUAT, (t, 1, 1))


def _walking(t: int) -> tuple[np.ndarray, np.ndarray]:
    """Trackers moving forward at 1 m/s and turning slowly."""
    pos, _ = _static(t)
    pos = pos.copy()
    pos[:, :, 2] += (np.arange(t) / 30.0)[:, None]
    yaw = 0.02 * np.arange(t)
    quat = np.zeros((t, 3, 4), np.float32)
    quat[..., 1] = np.sin(yaw / 2)[:, None]
    quat[..., 3] = np.cos(yaw / 2)[:, None]
    return pos, quat


def _floor_scene() -> Scene:
    rng = np.random.default_rng(0)
    floor = np.column_stack(
        [rng.uniform(-3, 3, 4000), np.zeros(4000), rng.uniform(-3, 3, 4000)]
    ).astype(np.float32)
    return Scene(points=floor, floor_height=0.0)


def test_window_seams_jump_less_with_inpainting(trained: S2Fusion) -> None:
    """On average over seeds: one window's noise alone can make either seam the smaller."""
    pos, quat = _static(64)
    jumps: dict[bool, list[float]] = {True: [], False: []}
    for seed in range(8):
        for inpaint in (True, False):
            run = run_offline(trained, pos, quat, seed=seed, inpaint=inpaint)
            assert run.seams == list(range(4, 64, 4))
            jumps[inpaint].append(seam_jump_mm(run.joints, run.seams))
    assert np.mean(jumps[True]) < np.mean(jumps[False])


def test_kept_frames_equal_the_published_ones(trained: S2Fusion) -> None:
    sampler = StreamingSampler(trained, seed=3)
    pos, quat = _walking(40)
    published: list[np.ndarray] = []  # world rot6d per frame
    checked = 0
    for t in range(40):
        out = sampler.push(pos[t], quat[t])
        if not out:
            continue
        run = sampler.last_run
        assert run is not None
        kept = run.known_mask.nonzero().flatten()
        if len(kept):
            local = run.motion[kept].reshape(-1, 22, 6)
            mats = rot6d_to_matrix(local.double())  # the window frame's rotations are the world's
            world = matrix_to_rot6d(mats).reshape(len(kept), -1).float().numpy()
            expected = np.stack(published[-len(kept) :])
            np.testing.assert_allclose(world, expected, atol=1e-5)
            # the kept frames are the ones just before the newest stride
            assert int(kept[-1]) == trained.cfg.window - len(out) - 1
            checked += 1
        published += [_rot6d(f.local_rot) for f in out]
    assert checked >= 5


def test_fixed_seed_identical_output(trained: S2Fusion) -> None:
    pos, quat = _walking(24)
    a = run_offline(trained, pos, quat, seed=7)
    b = run_offline(trained, pos, quat, seed=7)
    c = run_offline(trained, pos, quat, seed=8)
    np.testing.assert_array_equal(a.joints, b.joints)
    assert not np.array_equal(a.joints, c.joints)


def test_cold_start_indices_times_flush_and_world_placement(trained: S2Fusion) -> None:
    sampler = StreamingSampler(trained, seed=0)
    pos, quat = _walking(10)
    frames = []
    counts = []
    for t in range(10):
        out = sampler.push(pos[t], quat[t], t_capture_ns=1000 + t)
        counts.append(len(out))
        frames += out
    assert counts == [0, 0, 0, 4, 0, 0, 0, 4, 0, 0]  # stride 4, first run on the 4th frame
    frames += sampler.flush()
    assert sampler.flush() == []
    assert [f.index for f in frames] == list(range(10))
    assert [f.t_capture_ns for f in frames] == [1000 + t for t in range(10)]
    for f, p in zip(frames, pos, strict=True):
        np.testing.assert_allclose(f.joints[HEAD], p[0], atol=1e-5)  # the head on its tracker
        np.testing.assert_allclose(f.joints[0], f.root_translation, atol=1e-6)
        eye = f.local_rot @ np.swapaxes(f.local_rot, -1, -2)
        np.testing.assert_allclose(eye, np.tile(np.eye(3), (22, 1, 1)), atol=1e-5)
    with pytest.raises(ValueError, match="positions"):
        sampler.push(np.zeros((2, 3)), quat[0])
    with pytest.raises(ValueError, match="NaN"):
        sampler.push(np.full((3, 3), np.nan), quat[0])


def test_scene_feature_cached_while_the_body_stays() -> None:
    torch.manual_seed(0)
    run = tiny_config()
    model = S2Fusion(run.model, run.sampler)
    sampler = StreamingSampler(model, _floor_scene(), seed=0)
    pos, quat = _static(16)
    for t in range(16):
        sampler.push(pos[t], quat[t])
    assert (sampler.runs, sampler.scene_encodes) == (4, 1)
    moved = pos[0].copy()
    moved[:, 0] += 1.0  # one metre to the side: the window origin leaves its cell
    for _ in range(16):
        sampler.push(moved, quat[0])
    assert sampler.runs == 8 and sampler.scene_encodes >= 2
    with pytest.raises(ValueError, match="give the sampler a Scene"):
        StreamingSampler(model, None)


def test_run_offline_accepts_the_baseline() -> None:
    torch.manual_seed(0)
    run = tiny_config()
    model = Baseline(run.model, run.sampler)
    pos, quat = _walking(21)
    out = run_offline(model, pos, quat)
    assert out.joints.shape == (21, 22, 3) and out.rot6d.shape == (21, 132)
    assert out.seams[-1] == 20  # the flushed tail


# --- the public window steps --------------------------------------------------------------------


@pytest.fixture(scope="module")
def full_model() -> S2Fusion:
    """Every part on (prior, PAE, scene) and both guidance losses: all noise and all batch maths."""
    torch.manual_seed(0)
    run = tiny()
    return S2Fusion(run.model, run.sampler).eval()


def _alone(
    model: S2Fusion, scene: Scene, seed: int, pos: np.ndarray, quat: np.ndarray
) -> list[PoseFrame]:
    sampler = StreamingSampler(model, scene, seed=seed)
    frames = [f for t in range(len(pos)) for f in sampler.push(pos[t], quat[t], t)]
    return frames + sampler.flush()


def test_a_batched_pass_publishes_what_each_session_publishes_alone(full_model: S2Fusion) -> None:
    scene = _floor_scene()
    walk, static = _walking(22), _static(18)
    static[0][:, :, 0] += 0.5  # another place on the floor
    a = StreamingSampler(full_model, scene, seed=5)
    b = StreamingSampler(full_model, scene, seed=6)
    assert a.batch_key == b.batch_key
    out: dict[int, list[PoseFrame]] = {id(a): [], id(b): []}
    sizes = []
    for t in range(22):  # b starts a stride later: cold-start windows batched with warm ones
        a.add(walk[0][t], walk[1][t], t)
        if t >= 4:
            b.add(static[0][t - 4], static[1][t - 4], t - 4)
        due = [s for s in (a, b) if s.pending >= s.stride] if t < 21 else [a, b]  # then flush
        pairs = [(s, r) for s in due if (r := s.prepare()) is not None]
        if pairs:
            sizes.append(len(pairs))
            motions = sample_batch(full_model, [r for _, r in pairs])
            for (s, r), motion in zip(pairs, motions, strict=True):
                out[id(s)] += s.finish(r, motion)
    assert sizes == [1, 2, 2, 2, 2, 2]
    for sampler, (pos, quat), seed in ((a, walk, 5), (b, static, 6)):
        alone = _alone(full_model, scene, seed, pos, quat)
        batched = out[id(sampler)]
        assert [f.index for f in batched] == [f.index for f in alone] == list(range(len(pos)))
        assert [f.t_capture_ns for f in batched] == list(range(len(pos)))
        # Equal up to float32 rounding: a batched matrix product rounds a row differently (a few
        # ulp per window, ~6e-7 in the motion), and inpainting carries that into later windows.
        # Noise shared across the batch instead would change it: differences of order 0.1.
        for x, y in zip(batched, alone, strict=True):
            np.testing.assert_allclose(x.local_rot, y.local_rot, rtol=0, atol=1e-4)
            np.testing.assert_allclose(x.joints, y.joints, rtol=0, atol=1e-4)
    # and the seeds matter: the two sessions' noise really is their own
    other = _alone(full_model, scene, 7, *walk)
    assert not np.allclose(other[-1].joints, out[id(a)][-1].joints, atol=1e-3)


def test_prepare_publishes_nothing_and_finish_takes_only_the_current_request(
    trained: S2Fusion,
) -> None:
    sampler, other = StreamingSampler(trained, seed=0), StreamingSampler(trained, seed=1)
    assert sampler.prepare() is None and sampler.flush() == []
    pos, quat = _walking(6)
    for t in range(6):
        sampler.add(pos[t], quat[t], 100 + t)
        other.add(pos[t], quat[t])
    request = sampler.prepare()
    assert isinstance(request, WindowRequest)
    assert (sampler.pending, sampler.frames_out, sampler.runs) == (6, 0, 0)
    assert (
        request.n_new == 6 and request.first_index == 0 and request.times == tuple(range(100, 106))
    )
    assert request.known_mask is not None and not request.known_mask.any()  # cold start
    np.testing.assert_array_equal(request.head_world, pos[:, 0])
    (motion,) = sample_batch(trained, [request])
    assert motion.shape == (trained.cfg.window, 132)
    with pytest.raises(ValueError, match="motion must be"):
        sampler.finish(request, motion[:4])
    other_request = other.prepare()
    assert other_request is not None
    with pytest.raises(ValueError, match="current window request"):
        sampler.finish(other_request, motion)
    frames = sampler.finish(request, motion)
    assert [f.index for f in frames] == list(range(6)) and sampler.pending == 0
    with pytest.raises(ValueError, match="current window request"):
        sampler.finish(request, motion)  # finished already: never published twice
    sampler.add(pos[0], quat[0])
    warm = sampler.prepare()
    assert warm is not None and warm.known_mask is not None
    assert int(warm.known_mask.sum()) == 6  # the frames just published are kept


def test_sample_batch_refuses_windows_that_cannot_share_a_pass(trained: S2Fusion) -> None:
    pos, quat = _static(4)

    def request(steps: int | None = None, inpaint: bool = True) -> WindowRequest:
        s = StreamingSampler(trained, seed=0, steps=steps, inpaint=inpaint)
        for t in range(4):
            s.add(pos[t], quat[t])
        r = s.prepare()
        assert r is not None
        return r

    assert sample_batch(trained, []) == []
    plain = request()
    with pytest.raises(ValueError, match="batch_key"):
        sample_batch(trained, [plain, request(steps=2)])
    with pytest.raises(ValueError, match="batch_key"):
        sample_batch(trained, [plain, request(inpaint=False)])
    with pytest.raises(ValueError, match="another model"):
        sample_batch(S2Fusion(trained.cfg, trained.sampling).eval(), [plain])
    no_known = request(inpaint=False)
    assert no_known.known is None and no_known.known_mask is None


def test_add_refuses_to_overwrite_unpublished_frames(trained: S2Fusion) -> None:
    sampler = StreamingSampler(trained, seed=0)
    pos, quat = _static(trained.cfg.window + 1)
    for t in range(trained.cfg.window):
        sampler.add(pos[t], quat[t])
    with pytest.raises(ValueError, match="unpublished"):
        sampler.add(pos[-1], quat[-1])
    assert len(sampler.flush()) == trained.cfg.window  # a whole ring published at once
    sampler.add(pos[-1], quat[-1])
    assert sampler.pending == 1


# --- heights from the scene's floor ----------------------------------------------------------


def _lifted_scene(scene: Scene, dy: float) -> Scene:
    points = scene.points + np.array([0.0, dy, 0.0], np.float32)
    return Scene(points=points, floor_height=scene.floor_height + dy)


def _anchored(model: S2Fusion, anchor: bool) -> S2Fusion:
    out = S2Fusion(model.cfg, dataclasses.replace(model.sampling, floor_anchor=anchor))
    out.load_state_dict(model.state_dict())
    return out.eval()


@pytest.mark.parametrize("anchor", [True, False])
def test_a_world_lifted_with_its_floor_gives_the_same_pose_only_when_anchored(
    full_model: S2Fusion, anchor: bool
) -> None:
    model = _anchored(full_model, anchor)
    pos, quat = _walking(24)
    lift = np.array([0.0, 0.3, 0.0], np.float32)
    base = run_offline(model, pos, quat, _floor_scene(), seed=0)
    up = run_offline(model, pos + lift, quat, _lifted_scene(_floor_scene(), 0.3), seed=0)
    assert np.allclose(up.rot6d, base.rot6d, atol=1e-4) == anchor
    if anchor:  # the same pose, placed by the lifted head
        np.testing.assert_allclose(up.root - base.root, np.tile(lift, (24, 1)), atol=1e-4)


def test_window_heights_are_from_the_scene_floor_only_for_a_scene_model() -> None:
    torch.manual_seed(0)
    scene = _lifted_scene(_floor_scene(), 0.25)
    pos, quat = _static(1)
    origins = {}
    for use_scene in (True, False):
        run = tiny_config(use_scene=use_scene)
        sampler = StreamingSampler(S2Fusion(run.model, run.sampler), scene, seed=0)
        sampler.add(pos[0], quat[0])
        request = sampler.prepare()
        assert request is not None
        origins[use_scene] = float(request.frame.origin[1])
    assert origins == {True: pytest.approx(0.25), False: 0.0}


@pytest.mark.parametrize("align", [True, False])
def test_published_wrists_are_on_their_trackers_when_aligned(
    trained: S2Fusion, align: bool
) -> None:
    model = S2Fusion(trained.cfg, dataclasses.replace(trained.sampling, align_hands=align))
    model.load_state_dict(trained.state_dict())
    pos, quat = _walking(12)
    pos[:, 1:, 1] = 1.25  # hands well within reach (at 1.0 m a bent spine puts them out of it)
    out = run_offline(model.eval(), pos, quat, seed=0)
    error = np.linalg.norm(out.joints[:, [20, 21]] - pos[:, 1:], axis=-1)
    assert (error.max() < 1e-4) == align
    np.testing.assert_allclose(out.joints[:, HEAD], pos[:, 0], atol=1e-5)  # the head stays


def test_cold_start_padding_is_marked_invalid_to_the_model(full_model: S2Fusion) -> None:
    """Before the window fills, its repeated first frame is padding: the model is told so (the
    denoiser trains with short clips' padding masked), and a full window has none."""
    scene = _floor_scene()
    pos, quat = _walking(full_model.cfg.window + 1)
    sampler = StreamingSampler(full_model, scene, seed=2)
    n, k = sampler.window, 5
    for t in range(k):
        sampler.add(pos[t], quat[t])
    request = sampler.prepare()
    assert request is not None
    assert request.valid.tolist() == [[False] * (n - k) + [True] * k]
    motion = sample_batch(full_model, [request])[0]

    def direct(valid: torch.Tensor | None) -> torch.Tensor:
        with torch.no_grad():
            return full_model.sample(
                request.features,
                request.points,
                request.known,
                request.known_mask,
                [torch.Generator().manual_seed(request.seed)],
                scene_feature=full_model.encode_scene(request.crop),
                valid=valid,
            )[0]

    torch.testing.assert_close(motion, direct(request.valid), rtol=0, atol=1e-5)
    assert not torch.allclose(motion[n - k :], direct(None)[n - k :], atol=1e-3)
    sampler.finish(request, motion)
    for t in range(k, n + 1):
        sampler.add(pos[t], quat[t])
        if sampler.pending >= sampler.stride:
            last = sampler.prepare()
            assert last is not None
            sampler.finish(last, sample_batch(full_model, [last])[0])
    assert bool(last.valid.all())
