"""Training data: a per-frame motion cache built once, and windows → `Batch` on demand.

Building reads every clip once (read_mocap → retarget → 30 Hz SmplClip) and stores, per frame,
the local rotations as 6D (joint 0 global) and the root translation, all clips concatenated, in
one `.npz` keyed by a hash of the file list (paths, sizes, mtimes) and the settings, so a second
build is a cache hit and no epoch re-parses mocap. Why per frame and not per window: every batch
moves each window's world at random (yaw about +Y and a vertical offset, together with its
synthesized scene), which changes the tracker features, so they are computed per batch
(vectorised torch: FK, `trackers_from_fk`, `normalize_window`, `tracker_features`); stored
windows would also cost ~40x the space (N=120 frames per window at stride 10, ~1 GB for Bandai).
Training batches may also be augmented (`model.augment`: mirroring, body scale, time warping,
tracker noise and dropout); validation batches never are.

The validation split is by clip (never windows of one clip on both sides), deterministic for a
seed, and stratified: clips are ordered by stratum (Bandai `labels.json` content and style where
present, else the clip's folder) and every k-th is taken, so each stratum is represented in
proportion.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from model.augment import (
    Augmentation,
    WindowDraws,
    interpolate_frames,
    mirror_positions,
    mirror_rotations,
    scale_body,
    warp_times,
)
from model.batch import Batch
from model.config import ModelConfig
from model.data.readers import find_mocap_files, read_mocap
from model.data.retarget import retarget
from model.rotations import (
    matrix_to_rot6d,
    quat_to_matrix,
    rot6d_to_matrix,
    rot6d_to_quat,
    yaw_matrix,
)
from model.scene import crop_scene
from model.scene_synthesis import SynthesisConfig, synthesize_scene
from model.signals import normalize_window, tracker_features, trackers_from_fk
from model.skeleton import NUM_JOINTS, load_body
from model.skeleton_torch import forward_kinematics

CACHE_VERSION = 1
# Training scenes only need to cover the crop box around the head (±1 m): a small margin keeps
# the per-window synthesis cheap.
TRAIN_SYNTHESIS = SynthesisConfig(margin=1.2, density=300.0)
Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class DataSettings:
    """What the cache depends on. min_frames: shorter clips are dropped; clips shorter than a
    window give one window padded at its start (masked), like the streaming cold start."""

    fps: float = 30.0
    body: str = "neutral"
    min_frames: int = 30

    def digest(self, files: Sequence[Path]) -> str:
        h = hashlib.sha256(json.dumps({"v": CACHE_VERSION, **asdict(self)}).encode())
        for f in files:
            st = f.stat()
            h.update(f"{f.resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
        return h.hexdigest()


@dataclass
class MotionCache:
    """All clips' frames concatenated: local6d (F, 132) float32, root (F, 3) float32;
    clip_start (C + 1,) frame offsets; names/files/strata per clip."""

    local6d: np.ndarray
    root: np.ndarray
    clip_start: np.ndarray
    names: list[str]
    files: list[str]
    strata: list[str]
    skipped: list[str]
    digest: str
    body: str = "neutral"

    @property
    def num_clips(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.clip_start[-1])

    def clip_length(self, c: int) -> int:
        return int(self.clip_start[c + 1] - self.clip_start[c])

    def save(self, path: Path) -> None:
        # A per-process temporary name: two trainings may build the same cache at once.
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
        np.savez(
            tmp,
            local6d=self.local6d,
            root=self.root,
            clip_start=self.clip_start,
            names=np.array(self.names, dtype=np.str_),
            files=np.array(self.files, dtype=np.str_),
            strata=np.array(self.strata, dtype=np.str_),
            skipped=np.array(self.skipped, dtype=np.str_),
            digest=np.str_(self.digest),
            body=np.str_(self.body),
        )
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> MotionCache:
        with np.load(path, allow_pickle=False) as z:
            return cls(
                local6d=z["local6d"],
                root=z["root"],
                clip_start=z["clip_start"],
                names=z["names"].tolist(),
                files=z["files"].tolist(),
                strata=z["strata"].tolist(),
                skipped=z["skipped"].tolist(),
                digest=str(z["digest"]),
                body=str(z["body"]),
            )


def clip_stratum(path: Path) -> str:
    """Bandai's content/style label from a `labels.json` beside or above the file, else its
    folder name (so datasets are at least kept apart)."""
    name = path.name.split(".")[0]
    for folder in (path.parent, path.parent.parent):
        labels = _labels(folder / "labels.json")
        if name in labels:
            lab = labels[name]
            return f"{folder.name}/content={lab.get('content')}/style={lab.get('style')}"
    return path.parent.name


_LABELS: dict[Path, dict[str, dict[str, int]]] = {}


def _labels(path: Path) -> dict[str, dict[str, int]]:
    if path not in _LABELS:
        try:
            _LABELS[path] = json.loads(path.read_text()) if path.is_file() else {}
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: unreadable labels file: {exc}") from exc
    return _LABELS[path]


def _read_clip(
    path: Path, asf: Path | None, settings: DataSettings
) -> tuple[np.ndarray, np.ndarray] | str:
    """(local6d (T, 132), root (T, 3)) or the reason the clip was skipped."""
    is_amc = path.name.lower().endswith((".amc", ".amc.gz"))
    try:
        mocap = read_mocap(path, asf=asf if is_amc else None)
        clip = retarget(mocap, body=settings.body, target_fps=settings.fps)  # type: ignore[arg-type]
    except (ValueError, OSError, KeyError) as exc:
        return f"{path}: {exc}"
    if clip.num_frames < settings.min_frames:
        return f"{path}: {clip.num_frames} frames < min_frames {settings.min_frames}"
    local = quat_to_matrix(torch.from_numpy(clip.local_quat))
    six = matrix_to_rot6d(local).reshape(clip.num_frames, -1).numpy().astype(np.float32)
    return six, clip.root_translation.astype(np.float32)


def build_cache(
    paths: Sequence[str | Path],
    cache_dir: str | Path,
    *,
    settings: DataSettings = DataSettings(),
    asf: str | Path | None = None,
    workers: int = 1,
    log: Log = _stderr,
) -> MotionCache:
    """Read and retarget every mocap file under `paths` once; later calls load the cache."""
    cache_dir = Path(cache_dir)
    # The cache's own .npz files look like AMASS clips: never read them back as data.
    own = cache_dir.resolve()
    files = [f for f in find_mocap_files(paths) if own not in f.resolve().parents]
    if not files:
        raise ValueError(f"no mocap files under {[str(p) for p in paths]}")
    digest = settings.digest(files)
    cache_dir.mkdir(parents=True, exist_ok=True)
    target = cache_dir / f"motion-{digest[:16]}.npz"
    if target.is_file():
        cache = MotionCache.load(target)
        log(f"[data] cache hit {target}: {cache.num_clips} clips, {cache.num_frames} frames")
        return cache
    asf_path = Path(asf) if asf is not None else None
    six_all: list[np.ndarray] = []
    root_all: list[np.ndarray] = []
    names: list[str] = []
    kept: list[str] = []
    strata: list[str] = []
    skipped: list[str] = []
    t0 = time.monotonic()
    results = _map_clips(files, asf_path, settings, workers)
    for i, (path, res) in enumerate(zip(files, results, strict=True), start=1):
        if isinstance(res, str):
            skipped.append(res)
            log(f"[data] skipped {res}")
        else:
            six_all.append(res[0])
            root_all.append(res[1])
            names.append(path.name.split(".")[0])
            kept.append(str(path))
            strata.append(clip_stratum(path))
        if i % 50 == 0 or i == len(files):
            rate = i / max(time.monotonic() - t0, 1e-9)
            eta = (len(files) - i) / rate
            log(f"[data] {i}/{len(files)} clips read ({rate:.1f}/s, ETA {eta:.0f} s)")
    if not six_all:
        raise ValueError(f"none of the {len(files)} mocap files could be used: {skipped[:3]}")
    lengths = [len(s) for s in six_all]
    cache = MotionCache(
        local6d=np.concatenate(six_all),
        root=np.concatenate(root_all),
        clip_start=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        names=names,
        files=kept,
        strata=strata,
        skipped=skipped,
        digest=digest,
        body=settings.body,
    )
    cache.save(target)
    log(f"[data] wrote {target}: {cache.num_clips} clips, {cache.num_frames} frames")
    return cache


def _map_clips(
    files: list[Path], asf: Path | None, settings: DataSettings, workers: int
) -> list[tuple[np.ndarray, np.ndarray] | str]:
    if workers <= 1 or len(files) < 8:
        return [_read_clip(f, asf, settings) for f in files]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(
            pool.map(_read_clip, files, [asf] * len(files), [settings] * len(files), chunksize=8)
        )


def split_clips(strata: Sequence[str], fraction: float, seed: int) -> np.ndarray:
    """Boolean (C,) validation flags: stratified systematic sampling over clips."""
    c = len(strata)
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"val fraction must be in [0, 1), got {fraction}")
    val = np.zeros(c, dtype=bool)
    n_val = round(fraction * c)
    if n_val == 0 or c < 2:
        return val
    rng = np.random.default_rng(seed)
    order = sorted(range(c), key=lambda i: (strata[i], rng.random()))
    step = c / n_val
    start = rng.uniform(0, step)
    picks = [order[min(c - 1, int(start + k * step))] for k in range(n_val)]
    val[picks] = True
    return val


@dataclass(frozen=True)
class WindowIndex:
    """Windows as (clip, start) pairs; a negative start pads the window's beginning."""

    clip: np.ndarray
    start: np.ndarray

    def __len__(self) -> int:
        return len(self.clip)


def window_index(cache: MotionCache, clips: np.ndarray, window: int, stride: int) -> WindowIndex:
    """Every window of the selected clips (indices), `stride` apart, the last one end-aligned."""
    cl: list[int] = []
    st: list[int] = []
    for c in clips.tolist():
        n = cache.clip_length(c)
        starts = list(range(0, n - window + 1, stride)) if n >= window else [n - window]
        if n > window and starts[-1] + window < n:
            starts.append(n - window)
        cl += [c] * len(starts)
        st += starts
    return WindowIndex(np.asarray(cl, dtype=np.int64), np.asarray(st, dtype=np.int64))


class WindowDataset:
    """Windows of a MotionCache turned into `Batch`es in the window frame, with augmentation
    (random world yaw and vertical offset) and synthesized scene crops."""

    def __init__(
        self,
        cache: MotionCache,
        cfg: ModelConfig,
        *,
        val_fraction: float = 0.1,
        seed: int = 0,
        stride: int = 10,
        synthesis: SynthesisConfig = TRAIN_SYNTHESIS,
    ) -> None:
        self.cache, self.cfg, self.synthesis = cache, cfg, synthesis
        self.val_mask = split_clips(cache.strata, val_fraction, seed)
        all_clips = np.arange(cache.num_clips)
        self.train = window_index(cache, all_clips[~self.val_mask], cfg.window, stride)
        self.val = window_index(cache, all_clips[self.val_mask], cfg.window, stride)
        if len(self.train) == 0:
            raise ValueError("no training windows (every clip went to validation?)")
        body = load_body(cache.body)
        self.offsets = torch.tensor(body.offsets, dtype=torch.float32)
        self._local6d = torch.from_numpy(cache.local6d)
        self._root = torch.from_numpy(cache.root)
        self._quat: torch.Tensor | None = None
        self._quat_lock = threading.Lock()

    def describe(self) -> dict[str, object]:
        """For the checkpoint's training-data record."""
        return {
            "clips": self.cache.num_clips,
            "frames": self.cache.num_frames,
            "train_windows": len(self.train),
            "val_windows": len(self.val),
            "val_clips": [n for n, v in zip(self.cache.names, self.val_mask, strict=True) if v],
            "skipped": len(self.cache.skipped),
            "cache_digest": self.cache.digest,
        }

    def sample(
        self,
        split: str,
        batch_size: int,
        rng: np.random.Generator,
        *,
        scene: bool | None = None,
        offset: bool = False,
        cold_start: float = 0.0,
        augmentation: Augmentation | None = None,
    ) -> Batch:
        """Random windows of a split; offset: the random vertical world offset even without a
        scene (the no-scene ablation must see the augmentations the full denoiser sees);
        cold_start: this fraction of windows padded like a stream's first frames
        (`TrainConfig.cold_start`); augmentation: training windows only."""
        if split != "train" and augmentation is not None and augmentation.active:
            raise ValueError(f"{split} windows are never augmented")
        index = self.train if split == "train" else self.val
        if len(index) == 0:
            raise ValueError(f"no {split} windows")
        pick = rng.integers(len(index), size=batch_size)
        pad = None
        if cold_start > 0:  # drawn only then: runs without it keep their random sequence
            n = self.cfg.window
            real = rng.integers(1, n, size=batch_size)
            pad = np.where(rng.random(batch_size) < cold_start, n - real, 0)
        clips, starts = index.clip[pick], index.start[pick]
        return self.batch(
            clips, starts, rng, scene=scene, offset=offset, pad=pad, augmentation=augmentation
        )

    def batch(
        self,
        clips: np.ndarray,
        starts: np.ndarray,
        rng: np.random.Generator,
        *,
        scene: bool | None = None,
        augment: bool = True,
        offset: bool = False,
        pad: np.ndarray | None = None,
        augmentation: Augmentation | None = None,
    ) -> Batch:
        """The windows starting at `starts` of `clips`, in the window frame. augment=False keeps
        the captured world (no yaw, no offset; the scene still gets seeded furniture); offset:
        draw the vertical world offset also when there is no scene; pad (B,): at least this many
        leading frames are padding (repeats of the first real frame, masked); augmentation:
        mirrored / scaled / time-warped bodies and corrupted trackers (`model.augment`), its
        per-window draws taken from `rng` first."""
        aug = augmentation if augmentation is not None and augmentation.active else None
        draws = aug.draw(rng, len(clips)) if aug is not None else WindowDraws()
        cfg = self.cfg
        n = cfg.window
        with_scene = cfg.use_scene if scene is None else scene
        position = np.arange(n)[None]
        # Leading padding: before the clip's first frame, or asked for (cold start).
        lead = np.maximum(-starts, 0 if pad is None else pad)[:, None]
        mask = torch.from_numpy(position >= lead)
        local, root = self._frames(clips, starts, lead[:, 0], draws.speed)
        if draws.mirror is not None:
            flip = torch.from_numpy(np.flatnonzero(draws.mirror))
            local[flip] = mirror_rotations(local[flip])
            root[flip] = mirror_positions(root[flip])
        g_rot, joints = forward_kinematics(local, root, self.offsets)
        scale = None if draws.scale is None else torch.from_numpy(draws.scale).float()
        if scale is not None:
            joints = scale_body(joints, scale)
        yaw, dy, points = self._world(joints.numpy(), rng, with_scene, augment, offset)
        turn = yaw_matrix(torch.from_numpy(yaw).float())[:, None, None]  # (B, 1, 1, 3, 3)
        g_rot = turn @ g_rot
        joints = (turn @ joints.unsqueeze(-1)).squeeze(-1)
        joints[..., 1] += torch.from_numpy(dy).float()[:, None, None]
        t_rot, t_pos = trackers_from_fk(g_rot, joints)
        if aug is not None and aug.trackers:
            t_rot, t_pos = aug.corrupt_trackers(t_rot, t_pos, rng)
        rot_n, pos_n, wf = normalize_window(t_rot, t_pos)
        features = tracker_features(rot_n, pos_n, cfg.fps)
        joints_n = joints - wf.origin[:, None, None, :]
        root_rot = g_rot[:, :, 0]
        scene_pts = None
        if points is not None:
            scene_pts = torch.from_numpy(np.stack(points)) - wf.origin[:, None, :]
        local = torch.cat([root_rot[:, :, None], local[:, :, 1:]], dim=2)
        motion = matrix_to_rot6d(local).reshape(*mask.shape, -1)
        return Batch(
            features=features,
            motion=motion,
            joints=joints_n,
            root=joints_n[:, :, 0].contiguous(),
            scene_points=scene_pts,
            mask=mask,
            world_dy=torch.from_numpy(dy).float(),
            scale=scale,
        )

    def _frames(
        self, clips: np.ndarray, starts: np.ndarray, lead: np.ndarray, speed: np.ndarray | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Local rotations (B, N, 22, 3, 3) and roots (B, N, 3) of the windows' frames: the
        cached frames themselves, or (speed) resampled at fractional frame indices."""
        n = self.cfg.window
        first = self.cache.clip_start[clips]
        length = self.cache.clip_start[clips + 1] - first
        if speed is None:
            rel = starts[:, None] + np.maximum(np.arange(n)[None], lead[:, None])
            frame = first[:, None] + np.minimum(rel, length[:, None] - 1)
            six = self._local6d[frame].reshape(*frame.shape, NUM_JOINTS, 6)
            return rot6d_to_matrix(six), self._root[frame]
        t = warp_times(starts + lead, n - lead, length, n, speed)
        i0 = np.floor(t).astype(np.int64)
        i1 = np.minimum(i0 + 1, length[:, None] - 1)
        f0, f1 = first[:, None] + i0, first[:, None] + i1
        quat, alpha = self._quats(), torch.from_numpy(t - i0).float()
        return interpolate_frames(quat[f0], quat[f1], self._root[f0], self._root[f1], alpha)

    def _quats(self) -> torch.Tensor:
        """The cache's rotations as quaternions (F, 22, 4), converted once on first use (time
        warping slerps them; converting the sampled frames every batch cost more than the FK)."""
        with self._quat_lock:  # prefetching threads (LoopSettings.data_threads) share it
            if self._quat is None:
                # In chunks: bounded temporaries on the full corpus.
                six = self._local6d.reshape(-1, NUM_JOINTS, 6)
                self._quat = torch.cat([rot6d_to_quat(c) for c in six.split(65536)])
            return self._quat

    def _world(
        self,
        joints: np.ndarray,
        rng: np.random.Generator,
        with_scene: bool,
        augment: bool,
        offset: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray] | None]:
        """Per window: world yaw, vertical offset (with a scene, or when `offset`), and the scene
        crop in the moved world (not yet normalised: the caller subtracts the window origin)."""
        b = len(joints)
        synth = (
            self.synthesis
            if augment
            else replace(self.synthesis, world_offset=0.0, random_yaw=False)
        )
        if not with_scene:
            # By default no vertical offset without a scene: nothing would tell the model where
            # the floor went (the PAE, prior and baseline learn the captured height).
            yaw = rng.uniform(-np.pi, np.pi, b) if synth.random_yaw else np.zeros(b)
            w = synth.world_offset if offset else 0.0
            return yaw, rng.uniform(-w, w, b) if w > 0 else np.zeros(b), None
        sc = self.cfg.scene
        yaw, dy, points = np.zeros(b), np.zeros(b), []
        for i in range(b):
            s = synthesize_scene(joints[i], rng, synth, with_mesh=False)
            yaw[i], dy[i] = s.transform.yaw, s.transform.offset_y
            head = s.transform.points(joints[i][:, 15])
            points.append(
                crop_scene(
                    s.scene.points,
                    head,
                    sc.n_points,
                    rng,
                    origin=np.zeros(3),
                    half_width=sc.half_width,
                    below=sc.below,
                    above=sc.above,
                )
            )
        return yaw, dy, points

    def feature_stats(
        self, rng: np.random.Generator, windows: int = 512
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std (54,) of the tracker features over random augmented training windows."""
        feats = [b.features for b in self._stat_batches(rng, windows)]
        f = torch.cat(feats).reshape(-1, feats[0].shape[-1])
        return f.mean(0), f.std(0)

    def _stat_batches(self, rng: np.random.Generator, windows: int) -> list[Batch]:
        """The random augmented training batches (64 windows each, no scene) statistics read."""
        return [self.sample("train", 64, rng, scene=False) for _ in range(max(1, windows // 64))]
