"""Training data cache, clip-level split, and windows → Batch in the window frame."""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from model.augment import MIRROR_JOINTS, Augmentation, mirror_error_bound, mirror_positions
from model.batch import Batch
from model.config import get_config
from model.dataset import (
    MotionCache,
    WindowDataset,
    build_cache,
    clip_stratum,
    split_clips,
    window_index,
)
from model.rotations import rot6d_to_matrix
from model.scene_synthesis import contact_height
from model.signals import HEIGHT_COLUMNS
from model.skeleton import NUM_JOINTS, load_body
from model.skeleton_torch import forward_kinematics
from tests.model.model_helpers import three_walk_clips

CMU = Path(__file__).resolve().parents[2] / "assets" / "cmu"


@pytest.fixture(scope="module")
def mocap_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return three_walk_clips(tmp_path_factory.mktemp("mocap"))


@pytest.fixture(scope="module")
def cache(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> MotionCache:
    return build_cache([mocap_dir], tmp_path_factory.mktemp("cache"), log=lambda m: None)


def test_cache_hit_on_second_build(mocap_dir: Path, tmp_path: Path) -> None:
    logs: list[str] = []
    first = build_cache([mocap_dir], tmp_path, log=logs.append)
    assert any("wrote" in m for m in logs) and not any("cache hit" in m for m in logs)
    assert any("3/3 clips read" in m for m in logs)  # progress output
    logs.clear()
    second = build_cache([mocap_dir], tmp_path, log=logs.append)
    assert any("cache hit" in m for m in logs)
    assert len(list(tmp_path.glob("motion-*.npz"))) == 1
    assert np.array_equal(first.local6d, second.local6d)
    assert first.names == second.names == ["02_01", "02_02", "02_03"]
    # A different file list is a different cache.
    build_cache([mocap_dir / "02_01.amc.gz"], tmp_path, log=logs.append)
    assert len(list(tmp_path.glob("motion-*.npz"))) == 2


def test_cache_contents(cache: MotionCache) -> None:
    assert cache.num_clips == 3
    n = cache.clip_length(0)
    assert 80 <= n <= 90  # 343 frames at 120 Hz resampled to 30 Hz
    assert cache.local6d.shape == (3 * n, 132) and cache.root.shape == (3 * n, 3)
    assert cache.local6d.dtype == np.float32
    assert np.array_equal(cache.local6d[:n], cache.local6d[n : 2 * n])


def test_bad_files_are_skipped_and_counted(mocap_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "mixed"
    shutil.copytree(mocap_dir, d)
    (d / "02_09.amc.gz").write_bytes(b"not gzip")
    logs: list[str] = []
    c = build_cache([d], tmp_path / "cache", log=logs.append)
    assert c.num_clips == 3 and len(c.skipped) == 1 and "02_09.amc.gz" in c.skipped[0]
    assert any("skipped" in m and "02_09" in m for m in logs)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.bvh").write_text("HIERARCHY\n")
    with pytest.raises(ValueError, match="none of the 1 mocap files"):
        build_cache([bad], tmp_path / "cache", log=logs.append)
    with pytest.raises(ValueError, match="no mocap files"):
        build_cache([tmp_path / "cache"], tmp_path / "cache", log=logs.append)


def test_split_is_by_clip_stratified_and_seeded() -> None:
    strata = [f"s{k}" for k in range(3) for _ in range(10)]
    val = split_clips(strata, 0.2, seed=5)
    assert val.sum() == 6
    per = [int(val[k * 10 : (k + 1) * 10].sum()) for k in range(3)]
    assert per == [2, 2, 2]  # every stratum represented in proportion
    assert np.array_equal(val, split_clips(strata, 0.2, seed=5))
    assert not np.array_equal(val, split_clips(strata, 0.2, seed=6))
    assert split_clips(strata, 0.0, seed=0).sum() == 0
    with pytest.raises(ValueError, match="val fraction"):
        split_clips(strata, 1.0, seed=0)


def test_labels_give_strata(tmp_path: Path) -> None:
    (tmp_path / "bvh").mkdir()
    (tmp_path / "labels.json").write_text('{"a_walk_001": {"content": 2, "style": 5}}')
    assert clip_stratum(tmp_path / "bvh" / "a_walk_001.bvh.gz").endswith("content=2/style=5")
    assert clip_stratum(tmp_path / "bvh" / "other.bvh.gz") == "bvh"


def test_dataset_windows_never_share_clips(cache: MotionCache) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.34, seed=0, stride=4)
    train_clips, val_clips = set(ds.train.clip.tolist()), set(ds.val.clip.tolist())
    assert len(val_clips) == 1 and len(train_clips) == 2 and not train_clips & val_clips
    n = cache.clip_length(0)
    per_clip = len(range(0, n - 16 + 1, 4)) + (1 if (n - 16) % 4 else 0)
    assert len(ds.train) == 2 * per_clip


def test_short_clip_window_is_padded_and_masked(cache: MotionCache) -> None:
    idx = window_index(cache, np.array([0]), window=120, stride=10)
    n = cache.clip_length(0)
    assert idx.start.tolist() == [n - 120]  # one window, start padded
    ds = WindowDataset(cache, get_config("realtime").model, val_fraction=0.0)
    b = ds.batch(idx.clip, idx.start, np.random.default_rng(0), scene=False)
    assert b.mask.shape == (1, 120)
    assert (~b.mask[0, : 120 - n]).all() and b.mask[0, 120 - n :].all()


def test_batch_is_consistent_in_the_window_frame(cache: MotionCache) -> None:
    cfg = get_config("tiny").model
    ds = WindowDataset(cache, cfg, val_fraction=0.0, stride=4)
    b = ds.sample("train", 6, np.random.default_rng(1))
    assert b.features.shape == (6, 16, 54) and b.motion.shape == (6, 16, 132)
    assert b.scene_points is not None and b.scene_points.shape == (6, cfg.scene.n_points, 3)
    # Window origin: the head's first-frame horizontal position.
    assert torch.allclose(b.joints[:, 0, 15, [0, 2]], torch.zeros(6, 2), atol=1e-5)
    # Features hold the head/wrist positions of the target joints (layout: pos at 12:15 of 18).
    for k, j in enumerate((15, 20, 21)):
        assert torch.allclose(
            b.features[..., 18 * k + 12 : 18 * k + 15], b.joints[:, :, j], atol=1e-5
        )
    # Motion (local 6D, joint 0 global) + root reproduce the target joints by FK.
    local = rot6d_to_matrix(b.motion.reshape(6, 16, NUM_JOINTS, 6))
    offsets = torch.tensor(load_body().offsets, dtype=torch.float32)
    _, fk = forward_kinematics(local, b.root, offsets)
    assert torch.allclose(fk, b.joints, atol=1e-4)


def test_world_offset_moves_floor_and_body_together(cache: MotionCache) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    b = ds.sample("train", 16, np.random.default_rng(2))
    assert b.scene_points is not None
    heights, gaps = [], []
    for i in range(16):
        foot = contact_height(b.joints[i].numpy())
        floor = float(np.percentile(b.scene_points[i, :, 1].numpy(), 5))
        heights.append(foot)
        gaps.append(foot - floor)
    assert np.ptp(heights) > 0.2  # the world moved vertically from window to window...
    assert np.abs(gaps).max() < 0.02  # ...and the floor moved with the body
    # Without a scene there is no vertical offset (the floor could not be read).
    clips, starts = ds.train.clip[:4], ds.train.start[:4]
    turned = ds.batch(clips, starts, np.random.default_rng(3), scene=False)
    plain = ds.batch(clips, starts, np.random.default_rng(3), scene=False, augment=False)
    assert torch.allclose(turned.joints[..., 1], plain.joints[..., 1], atol=1e-5)
    assert not torch.allclose(turned.features, plain.features, atol=1e-3)  # yaw did change
    # offset=True (the no-scene ablation's denoiser) draws the vertical offset without a scene.
    lifted = ds.batch(clips, starts, np.random.default_rng(3), scene=False, offset=True)
    assert lifted.scene_points is None
    lift = (lifted.joints[..., 1] - plain.joints[..., 1]).mean(dim=(1, 2))
    assert lift.abs().max() > 0.01 and lift.abs().max() <= 0.5 + 1e-5
    assert torch.allclose(
        lifted.joints[..., 1] - plain.joints[..., 1], lift[:, None, None], atol=1e-4
    )


def test_real_bandai_clips_are_labelled_and_split_by_stratum(
    shared_data: Path, tmp_path: Path
) -> None:
    bvh = shared_data / "mocap" / "bandai-namco-1" / "bvh"
    styles = ("angry", "happy", "normal")
    files = [bvh / f"dataset-1_{c}_{s}_001.bvh.gz" for c in ("bow", "walk") for s in styles]
    files = [f for f in files if f.is_file()]
    assert len(files) >= 4
    cache = build_cache(files, tmp_path, log=lambda m: None)
    assert cache.num_clips == len(files) and not cache.skipped
    assert all("/content=" in s and "/style=" in s for s in cache.strata)
    assert len(set(cache.strata)) == len(files)  # each (content, style) pair is its own stratum
    ds = WindowDataset(cache, get_config("realtime").model, val_fraction=0.34, seed=0)
    assert 1 <= ds.val_mask.sum() <= len(files) - 1
    b = ds.sample("train", 4, np.random.default_rng(0))
    assert torch.isfinite(b.features).all() and torch.isfinite(b.motion).all()
    # Professional mocap on a flat floor: the synthesized floor sits under the feet.
    assert b.scene_points is not None
    for i in range(4):
        gap = contact_height(b.joints[i].numpy()) - float(np.percentile(b.scene_points[i, :, 1], 5))
        assert abs(gap) < 0.02


def test_taking_the_world_offset_back_out_restores_the_captured_heights(
    cache: MotionCache,
) -> None:
    """Each window carries its vertical offset; `without_world_offset` on chosen rows gives
    back the captured heights (trackers, joints, floor) and leaves the other rows lifted."""
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    clips, starts = ds.train.clip[:6], ds.train.start[:6]
    lifted = ds.batch(clips, starts, np.random.default_rng(4), scene=True)
    plain = ds.batch(clips, starts, np.random.default_rng(4), scene=True, augment=False)
    assert lifted.world_dy is not None and plain.world_dy is not None
    assert lifted.world_dy.abs().min() > 0 and not plain.world_dy.any()
    rows = torch.tensor([True, False, True, False, True, True])
    level = lifted.without_world_offset(rows)
    cols = list(HEIGHT_COLUMNS)
    torch.testing.assert_close(level.features[rows][..., cols], plain.features[rows][..., cols])
    torch.testing.assert_close(level.joints[rows][..., 1], plain.joints[rows][..., 1])
    torch.testing.assert_close(level.features[~rows], lifted.features[~rows])
    assert level.world_dy is not None and not level.world_dy[rows].any()
    assert level.scene_points is not None and lifted.scene_points is not None
    drop = lifted.scene_points[..., 1].mean(1) - level.scene_points[..., 1].mean(1)
    torch.testing.assert_close(drop, torch.where(rows, lifted.world_dy, 0.0))
    assert torch.equal(level.motion, lifted.motion)  # rotations do not depend on height


def test_cold_start_windows_are_padded_like_the_streaming_sampler(cache: MotionCache) -> None:
    """`pad` turns a window into a stream's cold start: its first frames repeat the first real
    one and are masked; the real frames are the unpadded window's."""
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    clips, starts = ds.train.clip[:3], ds.train.start[:3]
    pad = np.array([0, 5, 15])
    plain = ds.batch(clips, starts, np.random.default_rng(0), scene=False, augment=False)
    cold = ds.batch(clips, starts, np.random.default_rng(0), scene=False, augment=False, pad=pad)
    for row, p in enumerate(pad.tolist()):
        assert cold.mask[row].tolist() == [False] * p + [True] * (16 - p)
        torch.testing.assert_close(cold.motion[row, p:], plain.motion[row, p:])
        torch.testing.assert_close(cold.motion[row, :p], cold.motion[row, p].expand(p, -1))
        torch.testing.assert_close(cold.features[row, :p], cold.features[row, p].expand(p, -1))
    drawn = ds.sample("train", 32, np.random.default_rng(1), scene=False, cold_start=1.0)
    assert (~drawn.mask).any(dim=1).all() and drawn.mask[:, -1].all()  # k >= 1 real frames
    none = ds.sample("train", 32, np.random.default_rng(1), scene=False)
    assert not (~none.mask).any()  # (these clips are longer than the window)


# Recorded with the dataset as it was before the augmentations existed (commit 079242a^: tiny
# config, yaw kept, these three walk clips): a default config must give the same batches bit
# for bit, and leave the generator where it left it.
_BEFORE_AUGMENTATION = [
    (dict(scene=True, cold_start=0.5), "bc7a49c57f0c35cd", 2755218347450534414),
    (dict(scene=False, offset=True), "1c8d5113a1f361ae", 3893328472462677366),
]


def _digest(b: Batch) -> str:
    h = hashlib.sha256()
    for t in (b.features, b.motion, b.joints, b.root, b.scene_points, b.world_dy):
        if t is not None:
            h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize(("kwargs", "digest", "next_draw"), _BEFORE_AUGMENTATION)
def test_a_default_config_gives_the_batches_of_before_the_augmentations(
    cache: MotionCache, kwargs: dict, digest: str, next_draw: int
) -> None:
    cfg = get_config("tiny")
    ds = WindowDataset(cache, cfg.model, val_fraction=0.3, seed=0, stride=4)
    for aug in (None, Augmentation.from_train(cfg.train)):
        rng = np.random.default_rng(5)
        b = ds.sample("train", 6, rng, augmentation=aug, **kwargs)
        assert b.scale is None
        assert _digest(b) == digest
        assert rng.integers(1 << 62) == next_draw


FULL = Augmentation(
    mirror=0.5, scale=(0.85, 1.15), speed=(0.8, 1.25), pos_noise_m=0.005, rot_noise_deg=2.0,
    dropout=0.1,
)  # fmt: skip


def test_augmented_batches_are_finite_and_their_joints_are_fk_on_their_skeleton(
    cache: MotionCache,
) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    b = ds.sample("train", 8, np.random.default_rng(2), cold_start=0.5, augmentation=FULL)
    assert b.scale is not None and b.scale.shape == (8,)
    assert bool(((b.scale >= 0.85) & (b.scale <= 1.15)).all()) and b.scale.std() > 0
    for t in (b.features, b.motion, b.joints, b.root, b.scene_points):
        assert t is not None and bool(torch.isfinite(t).all())
    local = rot6d_to_matrix(b.motion.reshape(8, 16, NUM_JOINTS, 6))
    offsets = torch.tensor(load_body().offsets, dtype=torch.float32)
    for i in range(8):
        _, fk = forward_kinematics(local[i], b.root[i], offsets * b.scale[i])
        assert torch.allclose(fk, b.joints[i], atol=1e-4)
    # Rotations stay rotations through slerp and mirroring.
    det = torch.linalg.det(local)
    assert torch.allclose(det, torch.ones_like(det), atol=1e-4)


def _plain(ds: WindowDataset, clips: np.ndarray, starts: np.ndarray, aug: Augmentation) -> Batch:
    return ds.batch(clips, starts, np.random.default_rng(0), scene=False, augment=False,
                    augmentation=aug)  # fmt: skip


def test_mirrored_and_scaled_windows_are_the_reflected_and_scaled_ones(
    cache: MotionCache,
) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    clips, starts = np.array([0, 1]), np.array([0, 20])
    plain = _plain(ds, clips, starts, Augmentation())
    mirrored = _plain(ds, clips, starts, Augmentation(mirror=1.0))
    reflected = mirror_positions(plain.joints[:, :, list(MIRROR_JOINTS)])
    gap = (mirrored.joints - reflected).norm(dim=-1)
    # Each window is placed by its own head: the head's gap at the first frame moves it all.
    bound = mirror_error_bound(ds.offsets)
    assert bool((gap <= bound + bound[15] + 1e-5).all())
    # On the walk: under 2 cm anywhere (the skeleton's asymmetry, not an error of the batch).
    assert 1e-3 < gap.max() < 0.02
    # The mirrored walk's left wrist tracker follows the walk's right wrist, reflected.
    assert torch.allclose(mirrored.features[..., 18 + 12 : 18 + 15],
                          reflected[..., 20, :], atol=0.02)  # fmt: skip
    scaled = _plain(ds, clips, starts, Augmentation(scale=(1.1, 1.1)))
    # Captured world, floor at y = 0: the whole window, feet and root path, is 1.1 × as large.
    assert torch.allclose(scaled.joints, 1.1 * plain.joints, atol=1e-5)
    assert torch.allclose(scaled.motion, plain.motion)


def test_a_time_warped_window_plays_the_clip_at_its_speed(cache: MotionCache) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    clips = np.array([0, 0])
    plain = _plain(ds, clips, np.array([0, 16]), Augmentation())
    fast = _plain(ds, clips[:1], np.array([0]), Augmentation(speed=(2.0, 2.0)))
    frames = torch.cat([plain.motion[0], plain.motion[1]])  # clip frames 0..31
    assert torch.allclose(fast.motion[0], frames[::2], atol=1e-5)
    slow = _plain(ds, clips[:1], np.array([0]), Augmentation(speed=(0.5, 0.5)))
    assert torch.allclose(slow.motion[0, ::2], plain.motion[0, :8], atol=1e-5)
    mid = slow.motion[0, 1].reshape(22, 6)  # halfway between frames 0 and 1
    lo, hi = plain.motion[0, 0].reshape(22, 6), plain.motion[0, 1].reshape(22, 6)
    assert ((mid - lo).abs() <= (hi - lo).abs() + 1e-4).all()


def test_tracker_noise_and_dropout_reach_the_features_only(cache: MotionCache) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    clips, starts = np.array([0, 1, 2]), np.array([0, 8, 30])
    plain = _plain(ds, clips, starts, Augmentation())
    noisy = _plain(ds, clips, starts, Augmentation(pos_noise_m=0.01, rot_noise_deg=3.0))
    assert torch.allclose(noisy.motion[:, :, 6:], plain.motion[:, :, 6:])  # body untouched
    assert not torch.allclose(noisy.features, plain.features, atol=1e-3)
    dropped = _plain(ds, clips, starts, Augmentation(dropout=0.5))
    head = dropped.features[..., 12:15]
    held = (head[:, 1:] == head[:, :-1]).all(-1)  # a held head sample repeats the last one
    assert 0.3 < held.float().mean() < 0.7


def test_validation_windows_are_never_augmented(cache: MotionCache) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.34, seed=0, stride=4)
    with pytest.raises(ValueError, match="never augmented"):
        ds.sample("val", 2, np.random.default_rng(0), augmentation=FULL)
    assert ds.sample("val", 2, np.random.default_rng(0), augmentation=Augmentation()).scale is None


def test_batches_keep_their_scale_through_collate_and_the_offset_removal(
    cache: MotionCache,
) -> None:
    ds = WindowDataset(cache, get_config("tiny").model, val_fraction=0.0, stride=4)
    rng = np.random.default_rng(0)
    scaled = ds.sample("train", 2, rng, scene=False, offset=True, augmentation=FULL)
    plain = ds.sample("train", 3, rng, scene=False, offset=True)
    both = Batch.collate([scaled, plain])
    assert both.scale is not None and scaled.scale is not None
    assert torch.equal(both.scale, torch.cat([scaled.scale, torch.ones(3)]))
    assert Batch.collate([plain, plain]).scale is None
    back = scaled.without_world_offset(torch.ones(2, dtype=torch.bool))
    assert back.scale is scaled.scale
    with pytest.raises(ValueError, match=r"Batch\.scale"):
        dataclasses.replace(scaled, scale=torch.ones(3))
