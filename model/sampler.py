"""The streaming sampler: the service's path from tracker poses to published SMPL frames.

A ring holds the last N frames of tracker world poses (head, left, right: positions (3, 3) and
quaternions (3, 4) x, y, z, w). Every `stride` new frames it normalises the window, crops and
encodes the scene (the feature is cached while the window origin stays in one cell), runs the
window model with the frames it already published inside the window KEPT (inpainting), and
publishes the newest `stride` frames. Cold start pads the window by repeating the first frame
(never kept nor published, and marked invalid to the model, as training marks short clips).
`run_offline` drives the same code over a whole recording. A fixed seed gives identical output.

A window run has public steps, so that a caller (the service's model backend) can put the
windows of several sessions through ONE forward pass and keep every session's state itself:
`prepare` builds a `WindowRequest` (the window's model inputs and what publishing needs; plain
tensors and arrays, no reference to the sampler), `sample_batch` runs the model once over any
number of requests sharing a `batch_key`, `publish_window` turns a request's motion into the frames
to publish (stateless), and the sampler's `commit` takes them into its state. `push` is exactly
prepare → sample_batch → publish_window → commit. A window's noise comes from a seed derived from
(session seed, window index) (`window_seed`), so its result depends neither on what it is batched
with nor on which process runs it.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

from model.arm_ik import align_arms
from model.body_scale import BodyScale, StatureEstimator, to_model_space, to_world_space
from model.config import MOTION_DIM, ModelConfig, SamplerConfig, SceneConfig
from model.diffusion import Generators
from model.foot_align import FootContact, Ground, Support, align_feet
from model.rotations import matrix_to_rot6d, quat_to_matrix, rot6d_to_matrix
from model.scene import Scene, crop_box_mask
from model.scene_crop import CropSpec, crop_seed, crop_world, encoded_points, points_to_window
from model.signals import WindowFrame, normalize_window, tracker_features
from model.skeleton import HEAD, NUM_JOINTS
from model.skeleton_torch import forward_kinematics

MODEL_BODY = BodyScale()  # the user is the model's size (S = 1)
PREFILTER_MARGIN = np.float32(0.5)  # m of scene kept around the crop boxes (see `_crop`)


class WindowModel(Protocol):
    """What the sampler needs of a model (S2Fusion and the regression baseline provide it)."""

    cfg: ModelConfig
    sampling: SamplerConfig  # the weights' own sampling defaults
    offsets: Tensor

    @property
    def uses_scene(self) -> bool: ...

    def eval(self) -> WindowModel: ...

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None: ...

    def sample(
        self,
        features: Tensor,
        scene_points: Tensor | None = None,
        known: Tensor | None = None,
        known_mask: Tensor | None = None,
        generator: Generators = None,
        *,
        scene_feature: Tensor | None = None,
        sampling: SamplerConfig | None = None,
        valid: Tensor | None = None,
    ) -> Tensor: ...


@dataclass(frozen=True)
class PoseFrame:
    """One published frame, world frame. local_rot: (22, 3, 3) parent-relative, joint 0 global;
    root_translation: (3,) pelvis; joints: (22, 3); index: frame number since the stream began;
    t_capture_ns: the capture time given with that frame's trackers, if any; body_scale: the
    size S of the skeleton it is drawn on."""

    index: int
    local_rot: np.ndarray
    root_translation: np.ndarray
    joints: np.ndarray
    t_capture_ns: int | None = None
    body_scale: float = 1.0


@dataclass(frozen=True)
class WindowRun:
    """The last window the sampler ran, for inspection: motion (N, 132) in the window frame,
    the kept frames' mask (N,) and where the window frame lies in the world."""

    motion: Tensor
    known_mask: Tensor
    frame: WindowFrame


class BatchKey(NamedTuple):
    """What windows must share to go through one forward pass together."""

    model: int  # id() of the model object
    sampling: SamplerConfig  # what the model call and the publishing read (`_batch_part`)
    inpaint: bool  # inpainting windows always carry known frames (maybe none marked)
    scene: bool  # scene points given (with guidance: the penetration needs them for every row)


@dataclass(frozen=True, eq=False)  # identity: it holds arrays
class WindowRequest:
    """One window's model inputs and what publishing needs, built by `StreamingSampler.prepare`.

    features (1, N, 54); crop_spec: the window's scene crop as a recipe (`model.scene_crop`; its
    key names the crop: equal keys, equal crops, so an encoded feature may be reused); crop
    (1, P, 3): that crop in the window frame it is encoded in, and points (1, P, 3) the crop in
    THIS window's frame, for guidance only (both None when the sampler left the cutting to the
    backend: `materialize_crop`); known (1, N, 132) with known_mask
    (1, N): the published frames to keep (all false at cold start; both None without inpainting).
    head_world (n_new, 3), wrists_world (n_new, 2, 3) and wrists_quat (n_new, 2, 4), times: the
    frames the window publishes (their trackers); first_index: the index of the first of them;
    valid (1, N): False on cold-start padding; seed: this window's noise; owner: the sampler's
    process-unique id (only that sampler may commit the result); body_scale: the user's size S
    against the model's body (the features and crop are already divided by it; publishing draws
    the ×S skeleton); ground: the floor and scene surfaces under the new frames' feet, feet: the
    feet's contact after the frame before them (for `align_feet`; None: floor y = 0, no contact).
    """

    key: BatchKey
    seed: int
    owner: int
    features: Tensor
    crop_spec: CropSpec | None
    crop: Tensor | None
    points: Tensor | None
    known: Tensor | None
    known_mask: Tensor | None
    frame: WindowFrame
    head_world: np.ndarray
    wrists_world: np.ndarray
    wrists_quat: np.ndarray
    times: tuple[int | None, ...]
    first_index: int
    valid: Tensor
    body_scale: float = 1.0
    ground: Ground | None = None
    feet: FootContact | None = None

    @property
    def n_new(self) -> int:
        return len(self.head_world)

    @property
    def crop_key(self) -> str | None:
        return None if self.crop_spec is None else self.crop_spec.key


@dataclass(frozen=True)
class WindowResult:
    """What a window publishes, world frame: local_rot (n, 22, 3, 3) joint 0 global, root (n, 3),
    joints (n, 22, 3), rot6d (n, 132) (the sampler keeps it for inpainting), the window's
    whole motion (N, 132) in its own frame, for inspection, and the feet's contact after its last
    frame (None: the feet were not aligned; the sampler keeps it for the next window)."""

    local_rot: np.ndarray
    root: np.ndarray
    joints: np.ndarray
    rot6d: np.ndarray
    motion: Tensor
    feet: FootContact | None = None


class SceneFeatureCache:
    """Encoded scene crops by `crop_key` (least recently used dropped past `capacity`); a memo
    only: a miss is encoded again, with the same result. Safe to share between threads."""

    def __init__(self, capacity: int = 64) -> None:
        self.capacity = capacity
        self._items: OrderedDict[str, Tensor] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: str) -> Tensor | None:
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return hit

    def put(self, key: str, feature: Tensor) -> None:
        with self._lock:
            self._items[key] = feature
            self._items.move_to_end(key)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)


_SAMPLER_IDS = itertools.count(1)  # names each sampler (process-unique): only it commits


def window_seed(session_seed: int, window_index: int) -> int:
    """The seed of one window's noise: a function of the session's seed and the index of the
    first frame the window publishes, so every backend draws the same noise for it."""
    state = np.random.SeedSequence([session_seed & (2**63 - 1), window_index]).generate_state(2)
    return int((int(state[0]) << 31 ^ int(state[1])) & (2**63 - 1))


@dataclass(frozen=True)
class _SceneSubset:
    lo: np.ndarray  # (3,) world box holding `points`
    hi: np.ndarray
    points: np.ndarray  # the scene's points inside it, in scene order


@dataclass
class _SceneCrop:
    key: tuple[int, ...]  # the origin's cache cell (and the body size)
    spec: CropSpec
    world_points: np.ndarray | None = None  # (P, 3) world frame, model size (None: not cut here)
    encoded_points: Tensor | None = None  # (1, P, 3) in the window frame it is encoded in


class StreamingSampler:
    def __init__(
        self,
        model: WindowModel,
        scene: Scene | None = None,
        sampling: SamplerConfig | None = None,
        *,
        seed: int = 0,
        stride: int | None = None,
        inpaint: bool = True,
        guidance: bool = True,
        steps: int | None = None,
        body: BodyScale | StatureEstimator = MODEL_BODY,
    ) -> None:
        """sampling: how windows are sampled (None: the model's own defaults); stride, steps
        and guidance=False are shorthands applied on top of it (`with_sampling`). body: the
        user's size against the model's body, fixed, or estimated online by the given
        estimator (S = 1 until it freezes; `model.body_scale`)."""
        cfg = model.cfg
        if model.uses_scene and scene is None:
            raise ValueError("this model uses the scene (use_scene): give the sampler a Scene")
        self.model = model.eval()
        self.scene = scene
        self.window = cfg.window
        base = model.sampling if sampling is None else sampling
        self.sampling = with_sampling(base, stride=stride, steps=steps, guidance=guidance)
        self.sampling.check_for(cfg)
        self.stride = self.sampling.stride  # the service's adaptive stride may raise it
        self.inpaint = inpaint
        self.seed = seed
        self._id = next(_SAMPLER_IDS)
        self._features = SceneFeatureCache(capacity=1)  # `push`'s own; the service shares one
        # Crops only for a model that reads the scene; any model's feet stand on its surfaces.
        cropping = scene is not None and model.uses_scene
        self.scene_hash = scene.content_hash() if cropping and scene is not None else None
        # Window heights from the scene's floor (floor_anchor); world y = 0 without one.
        anchored = scene is not None and model.uses_scene and self.sampling.floor_anchor
        self._floor = float(scene.floor_height) if scene is not None and anchored else 0.0
        # The floor the body stands on (S scales about it): the scene's, else y = 0 (calibrated
        # tracking space).
        self._ground = float(scene.floor_height) if scene is not None else 0.0
        self.estimator: StatureEstimator | None = None
        self.body = MODEL_BODY
        if isinstance(body, StatureEstimator):
            self.estimator, self.body = body, BodyScale(1.0, "estimating")
        else:
            self.body = body
        # Fixed-size windows, shifted by one row per frame: the model's input with no per-window
        # stacking. Before the window fills, the rows before the first frame repeat it (the
        # cold-start padding).
        n = self.window
        self._pos = np.zeros((n, 3, 3), np.float32)
        self._quat = np.zeros((n, 3, 4), np.float32)
        self._times: deque[int | None] = deque(maxlen=n)
        self._published = np.zeros((n, MOTION_DIM), np.float32)  # world rot6d, newest last
        self._n_published = 0  # rows of _published that hold frames (at most the window)
        self.frames_in = 0
        self.frames_out = 0
        self.runs = 0
        self.scene_encodes = 0
        self._crop: _SceneCrop | None = None
        self._subset: _SceneSubset | None = None
        self.last_run: WindowRun | None = None
        self._feet: FootContact | None = None  # the feet's contact after the last published frame
        self._support = Support.of(scene)  # the scene's surfaces above its floor, for the feet
        # Samplers with equal keys may have their windows sampled in one `sample_batch`. Fixed
        # for the sampler's life (its sampling, scene and inpainting are), so built once here
        # rather than for every window.
        points = scene is not None and self.sampling.guided
        self.batch_key = BatchKey(id(self.model), _batch_part(self.sampling), inpaint, points)

    @property
    def pending(self) -> int:
        return self.frames_in - self.frames_out

    @property
    def frames_held(self) -> int:
        """Real frames in the window (the rows before them are cold-start padding)."""
        return min(self.frames_in, self.window)

    @property
    def window_fill(self) -> float:
        """Share of the window that holds real frames, 0 to 1."""
        return self.frames_held / self.window

    def add(
        self, positions: np.ndarray, quats: np.ndarray, t_capture_ns: int | None = None
    ) -> None:
        """Queue one frame of tracker poses (3, 3) / (3, 4) without running the model."""
        pos = np.asarray(positions, dtype=np.float32)
        quat = np.asarray(quats, dtype=np.float32)
        if pos.shape != (3, 3) or quat.shape != (3, 4):
            raise ValueError(
                f"expected positions (3, 3) and quats (3, 4), got {pos.shape} {quat.shape}"
            )
        if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
            raise ValueError("tracker poses contain NaN or inf")
        if self.pending >= self.window:  # the ring would drop a frame nobody has published yet
            raise ValueError(f"{self.pending} frames wait unpublished: run a window before adding")
        if self.frames_in == 0:
            self._pos[:] = pos
            self._quat[:] = quat
        else:
            _shift_in(self._pos, pos[None])
            _shift_in(self._quat, quat[None])
        self._times.append(t_capture_ns)
        self.frames_in += 1
        est = self.estimator
        if est is not None and not est.frozen:
            s = est.add(float(pos[0, 1]) - self._ground)
            if s is not None:
                if s != self.body.value:  # frames drawn for another size are not kept
                    self._n_published = 0
                self.body = BodyScale(s, "estimated" if est.frozen else "estimating")

    def push(
        self, positions: np.ndarray, quats: np.ndarray, t_capture_ns: int | None = None
    ) -> list[PoseFrame]:
        """Add one frame of tracker poses; returns the frames this call published (maybe none)."""
        self.add(positions, quats, t_capture_ns)
        return self._run() if self.pending >= self.stride else []

    def flush(self) -> list[PoseFrame]:
        """Publish the frames still pending (end of a recording)."""
        return self._run()

    def _run(self) -> list[PoseFrame]:
        request = self.prepare()
        if request is None:
            return []
        motion = sample_batch(self.model, [request], scene_cache=self._features)[0]
        return self.finish(request, motion)

    # --- one window, in steps -----------------------------------------------------------------

    def prepare(self, *, cut_crop: bool = True) -> WindowRequest | None:
        """The window that publishes every pending frame, or None when none is pending.

        Publishes nothing: until `commit` the sampler's frames stay pending. (The scene crop is
        chosen here, and kept while the window origin stays in one cache cell. cut_crop false:
        the request carries only its recipe, for a backend that holds the scene itself.)
        """
        n_new = self.pending
        if n_new == 0:
            return None
        pos, quat = self._pos, self._quat
        scale = self.body.value
        model_pos = to_model_space(pos, scale, self._ground)
        with torch.no_grad():
            rot = quat_to_matrix(torch.from_numpy(quat))
            rot_n, pos_n, frame = normalize_window(
                rot,
                torch.from_numpy(model_pos),
                floor=self._floor,
            )
            features = tracker_features(rot_n, pos_n, self.model.cfg.fps)[None].float()
        crop, points = self._scene_for(pos, frame, cut_crop)
        known, known_mask = self._known() if self.inpaint else (None, None)
        return WindowRequest(
            key=self.batch_key,
            seed=window_seed(self.seed, self.frames_out),
            owner=self._id,
            features=features,
            crop_spec=None if crop is None else crop.spec,
            crop=None if crop is None else crop.encoded_points,
            points=points,
            known=known,
            known_mask=known_mask,
            frame=frame,
            head_world=pos[self.window - n_new :, 0].copy(),
            wrists_world=pos[self.window - n_new :, 1:].copy(),
            wrists_quat=quat[self.window - n_new :, 1:].copy(),
            times=tuple(self._times)[-n_new:],
            first_index=self.frames_out,
            valid=self._valid(),
            body_scale=scale,
            ground=self._support.near(pos[self.window - n_new :, 0])
            if self.sampling.align_feet
            else None,
            feet=self._feet,
        )

    def finish(self, request: WindowRequest, motion: Tensor) -> list[PoseFrame]:
        """Publish the request's frames from the motion (N, 132) the model gave its window."""
        return self.commit(request, publish_window(self.model, request, motion))

    def commit(self, request: WindowRequest, result: WindowResult) -> list[PoseFrame]:
        """Take a window's published frames into the sampler (inpainting keeps them) and return
        them; the request must be this sampler's current one."""
        if request.owner != self._id or request.first_index != self.frames_out:
            raise ValueError("not this sampler's current window request (another's, or finished)")
        if tuple(result.motion.shape) != (self.window, MOTION_DIM):
            raise ValueError(
                f"motion must be ({self.window}, {MOTION_DIM}), got {tuple(result.motion.shape)}"
            )
        n = len(result.rot6d)
        if n != request.n_new:
            raise ValueError(f"the window publishes {request.n_new} frames, the result has {n}")
        self.runs += 1
        mask = request.known_mask
        kept = torch.zeros(self.window, dtype=torch.bool) if mask is None else mask[0]
        self.last_run = WindowRun(result.motion, kept, request.frame)
        _shift_in(self._published, result.rot6d)
        self._feet = result.feet
        self._n_published = min(self.window, self._n_published + n)
        out: list[PoseFrame] = []
        for i in range(n):
            out.append(
                PoseFrame(
                    index=self.frames_out,
                    local_rot=result.local_rot[i],
                    root_translation=result.root[i],
                    joints=result.joints[i],
                    t_capture_ns=request.times[i],
                    body_scale=request.body_scale,
                )
            )
            self.frames_out += 1
        return out

    def _valid(self) -> Tensor:
        """(1, N) True on the window's real frames, False on the cold-start padding before them."""
        return (torch.arange(self.window) >= self.window - self.frames_held)[None]

    def _known(self) -> tuple[Tensor, Tensor]:
        """Published frames inside the window: (1, N, 132) and mask (1, N) (joint 0's world
        rotation is its window-frame one: the frames differ by a translation only).

        Given even when nothing is marked (cold start): the sampler then draws the same noise
        for every window, whichever windows it is batched with.
        """
        known = torch.zeros(1, self.window, MOTION_DIM)
        mask = torch.zeros(1, self.window, dtype=torch.bool)
        n_known = min(self._n_published, self.window - self.pending)
        if n_known > 0:
            end = self.window - self.pending
            published = self._published[self.window - n_known :]
            known[0, end - n_known : end] = torch.from_numpy(published)
            mask[0, end - n_known : end] = True
        return known, mask

    # --- scene ---------------------------------------------------------------------------------

    def _scene_for(
        self, pos: np.ndarray, frame: WindowFrame, cut: bool
    ) -> tuple[_SceneCrop | None, Tensor | None]:
        """The window's scene crop (kept while the window origin stays in one cache cell), cut
        here when `cut`, and its points in this window's frame (1, P, 3) for guidance."""
        if self.scene is None or self.scene_hash is None:  # no scene, or one only for the feet
            return None, None
        cfg = self.model.cfg.scene
        scale = self.body.value
        origin = frame.origin.numpy()  # in the model's body size
        cell = self.sampling.cache_region
        key = tuple(np.floor(origin[[0, 2]] / cell).astype(int).tolist())
        if scale != 1.0:
            key += (round(scale * 1e4),)
        crop = self._crop
        if crop is None or crop.key != key:
            # Cut in the world around the real heads, then sized like the trackers.
            spec = CropSpec(
                scene=self.scene_hash,
                heads=pos[:, 0].copy(),
                origin=to_world_space(origin, scale, self._ground),
                seed=crop_seed(self.seed, self.scene_encodes),
                scale=scale,
                ground=self._ground,
                frame=frame,
            )
            self.scene_encodes += 1
            crop = self._crop = _SceneCrop(key, spec)
        if not cut:
            return crop, None
        if crop.world_points is None:
            crop.world_points = crop_world(crop.spec, self._subset_for(crop.spec), cfg)
            crop.encoded_points = encoded_points(crop.spec, crop.world_points)
        if not self.sampling.guided:  # only the penetration guidance reads the points
            return crop, None
        points = points_to_window(torch.from_numpy(crop.world_points), frame)[None]
        return crop, points.float()

    def _subset_for(self, spec: CropSpec) -> np.ndarray:
        """Scene points that give `spec` the crop of the whole scene, from a kept subset.

        The subset holds every scene point within PREFILTER_MARGIN of the boxes around all the
        heads, in scene order, so crop_scene finds the same points in the same order and draws
        the same random picks: the same crop, from a fraction of the points. It is rebuilt when
        the body leaves it.
        """
        assert self.scene is not None
        cfg = self.model.cfg.scene
        heads = spec.heads
        below = np.array([cfg.half_width, cfg.below, cfg.half_width], np.float32)
        above = np.array([cfg.half_width, cfg.above, cfg.half_width], np.float32)
        lo, hi = heads.min(axis=0) - below, heads.max(axis=0) + above
        sub = self._subset
        if sub is None or (lo < sub.lo).any() or (hi > sub.hi).any():
            lo, hi = lo - PREFILTER_MARGIN, hi + PREFILTER_MARGIN
            pts = self.scene.points
            sub = self._subset = _SceneSubset(lo, hi, pts[((pts >= lo) & (pts <= hi)).all(axis=1)])
        # crop_scene reads points outside its boxes only when its boxes hold none (it then takes
        # the nearest ones): a point in the first head's box (always one of them) rules that out.
        box = crop_box_mask(sub.points, heads[0], cfg.half_width, cfg.below, cfg.above)
        return sub.points if box.any() else self.scene.points


def materialize_crop(
    request: WindowRequest, scene_points: np.ndarray, cfg: SceneConfig
) -> tuple[WindowRequest, np.ndarray]:
    """The request with its crop cut from the scene's points (for a backend that holds the
    scene: the sampler left only the recipe), and the crop's world points (a backend may keep
    them for the requests that name the same crop: `materialize_cut`)."""
    if request.crop_spec is None:
        raise ValueError("the request has no scene crop to cut")
    world = crop_world(request.crop_spec, scene_points, cfg)
    return materialize_cut(request, world), world


def materialize_cut(request: WindowRequest, world: np.ndarray) -> WindowRequest:
    """The request with its crop filled in from the crop's world points (P, 3), model size."""
    assert request.crop_spec is not None
    points = None
    if request.key.scene:  # guidance reads the crop in this window's frame
        points = points_to_window(torch.from_numpy(world), request.frame)[None].float()
    crop = encoded_points(request.crop_spec, world)
    return dataclasses.replace(request, crop=crop, points=points)


def sample_batch(
    model: WindowModel,
    requests: Sequence[WindowRequest],
    *,
    scene_cache: SceneFeatureCache | None = None,
    nets: object | None = None,
) -> list[Tensor]:
    """Motion (N, 132) on the CPU for each request, from ONE `model.sample` over their windows.

    The requests must share a `batch_key`. Row i's noise comes from request i's seed alone, so
    each window gets what it would get sampled by itself (up to the rounding of batched matrix
    products). Scene crops are encoded here (those not in `scene_cache`, in one batch). `nets`:
    an optimised runtime of the model's networks (`model.runtime`), else the model's own.
    """
    if not requests:
        return []
    key = requests[0].key
    if any(r.key != key for r in requests):
        raise ValueError("sample_batch needs requests of one batch_key (model, sampling…)")
    if key.model != id(model):
        raise ValueError("sample_batch got requests built for another model")
    dev = model.offsets.device  # the model may live on a GPU; the rings stay on the CPU
    generators = [torch.Generator().manual_seed(r.seed) for r in requests]
    extra = {} if nets is None else {"nets": nets}
    # Without guidance nothing needs autograd: inference mode skips its bookkeeping entirely.
    with torch.no_grad() if key.sampling.guided else torch.inference_mode():
        features = _scene_features(model, requests, scene_cache, dev, nets)
        motion = model.sample(
            torch.cat([r.features for r in requests]).to(dev),
            _stack([r.points for r in requests], dev),
            _stack([r.known for r in requests], dev),
            _stack([r.known_mask for r in requests], dev),
            generators,
            scene_feature=features,
            sampling=key.sampling,
            valid=_padding_mask([r.valid for r in requests], dev),
            **extra,
        )
    return list(motion.cpu().unbind(0))


def _scene_features(
    model: WindowModel,
    requests: Sequence[WindowRequest],
    cache: SceneFeatureCache | None,
    dev: torch.device,
    nets: object | None,
) -> Tensor | None:
    """(B, S) encoded crops of the requests (None when the model does not use the scene)."""
    if not model.uses_scene:
        return None
    found: list[Tensor | None] = []
    for r in requests:
        if r.crop is None or r.crop_key is None:
            raise ValueError("this model uses the scene: the request has no scene crop")
        found.append(None if cache is None else cache.get(r.crop_key))
    missing = [i for i, f in enumerate(found) if f is None]
    if missing:
        crops = torch.cat([requests[i].crop for i in missing]).to(dev)  # type: ignore[misc]
        encode = getattr(nets, "encode_scene", None) or model.encode_scene
        encoded = encode(crops)
        if encoded is None:
            raise ValueError("the model's scene encoder gave no feature")
        for j, i in enumerate(missing):
            found[i] = encoded[j : j + 1]
            key = requests[i].crop_key
            if cache is not None and key is not None:
                cache.put(key, encoded[j : j + 1])
    return torch.cat([f for f in found if f is not None])


def publish_window(model: WindowModel, request: WindowRequest, motion: Tensor) -> WindowResult:
    """Window-frame motion (N, 132) → the frames the window publishes, world frame, on the ×S
    skeleton (`body_scale`), root placed by the tracked head; the feet on the ground
    (`align_feet`), then the hands aligned to their trackers (`align_hands`). Stateless."""
    window = model.cfg.window
    if tuple(motion.shape) != (window, MOTION_DIM):
        raise ValueError(f"motion must be ({window}, {MOTION_DIM}), got {tuple(motion.shape)}")
    n = request.n_new
    offsets = model.offsets.detach().cpu().float() * request.body_scale
    with torch.inference_mode():
        local = rot6d_to_matrix(motion[window - n :].reshape(-1, NUM_JOINTS, 6))
        g_rot, joints = forward_kinematics(local, torch.zeros(n, 3), offsets)
        root = torch.from_numpy(request.head_world).float() - joints[:, HEAD]
        joints = joints + root[:, None]
    local_np, root_np, joints_np = local.numpy(), root.numpy(), joints.numpy()
    g_np, feet = g_rot.numpy(), None
    sp = request.key.sampling
    if sp.align_feet:  # before the hands: lifting the root moves the shoulders too
        ground = Ground(0.0) if request.ground is None else request.ground
        aligned = align_feet(
            local_np, g_np, joints_np, root_np, ground, request.feet, fps=model.cfg.fps
        )
        local_np, g_np, joints_np = aligned.local, aligned.global_rot, aligned.joints
        root_np, feet = aligned.root, aligned.contact
    if sp.align_hands:
        wrist_rot = quat_to_matrix(torch.from_numpy(request.wrists_quat)).numpy()
        local_np, joints_np = align_arms(local_np, g_np, joints_np, request.wrists_world, wrist_rot)
        local_np, joints_np = local_np.astype(np.float32), joints_np.astype(np.float32)
    rot6d = np.concatenate([local_np[..., :, 0], local_np[..., :, 1]], axis=-1)  # 6D: c1, c2
    result = rot6d.reshape(n, MOTION_DIM)
    return WindowResult(local_np, root_np, joints_np, result, motion, feet)


def _shift_in(ring: np.ndarray, rows: np.ndarray) -> None:
    """Append rows (k, ...) to a fixed-size ring (n, ...) whose newest row is last."""
    k = len(rows)
    if k >= len(ring):
        ring[:] = rows[k - len(ring) :]
        return
    ring[:-k] = ring[k:]  # numpy copies overlapping slices as if through a temporary
    ring[-k:] = rows


_SAMPLER_SIDE = SamplerConfig()


def _batch_part(sp: SamplerConfig) -> SamplerConfig:
    """`sp` with the settings only the sampler reads (when a window runs, where its floor and
    crop cell are) at fixed values: windows that differ only in them sample alike."""
    d = _SAMPLER_SIDE
    return dataclasses.replace(
        sp, stride=d.stride, floor_anchor=d.floor_anchor, cache_region=d.cache_region
    )


def with_sampling(
    base: SamplerConfig,
    *,
    stride: int | None = None,
    steps: int | None = None,
    guidance: bool = True,
) -> SamplerConfig:
    """`base` with a stride or step count given (None: base's) and guidance turned off when
    `guidance` is false (true: base's guidance, whatever it has on)."""
    out = dataclasses.replace(
        base,
        stride=base.stride if stride is None else stride,
        steps=base.steps if steps is None else steps,
    )
    return out if guidance else out.unguided()


def _stack(parts: list[Tensor | None], dev: torch.device) -> Tensor | None:
    present = [p for p in parts if p is not None]
    if not present:
        return None
    if len(present) != len(parts):  # equal batch keys rule this out
        raise ValueError("some windows of the batch lack an input the others have")
    return torch.cat(present).to(dev)


def _padding_mask(valid: list[Tensor], dev: torch.device) -> Tensor | None:
    """The batch's valid mask (B, N), or None when no window is padded (the unmasked path)."""
    stacked = torch.cat(valid)
    return None if bool(stacked.all()) else stacked.to(dev)


@dataclass
class OfflineResult:
    """A whole sequence: local_rot (T, 22, 3, 3), root (T, 3), joints (T, 22, 3), rot6d (T, 132),
    and seams: the first frame of every published chunk after the first."""

    local_rot: np.ndarray
    root: np.ndarray
    joints: np.ndarray
    rot6d: np.ndarray
    seams: list[int]


def run_offline(
    model: WindowModel,
    tracker_pos: np.ndarray,
    tracker_quat: np.ndarray,
    scene: Scene | None = None,
    *,
    seed: int = 0,
    sampling: SamplerConfig | None = None,
    stride: int | None = None,
    inpaint: bool = True,
    guidance: bool = True,
    steps: int | None = None,
) -> OfflineResult:
    """Run the streaming sampler over tracker poses (T, 3, 3), (T, 3, 4) and collect every frame."""
    pos = np.asarray(tracker_pos)
    quat = np.asarray(tracker_quat)
    if pos.ndim != 3 or pos.shape[1:] != (3, 3) or quat.shape != (len(pos), 3, 4):
        raise ValueError(f"expected (T, 3, 3) and (T, 3, 4), got {pos.shape} and {quat.shape}")
    sampler = StreamingSampler(
        model,
        scene,
        sampling,
        seed=seed,
        stride=stride,
        inpaint=inpaint,
        guidance=guidance,
        steps=steps,
    )
    frames: list[PoseFrame] = []
    seams: list[int] = []
    for t in range(len(pos)):
        chunk = sampler.push(pos[t], quat[t])
        if chunk and frames:
            seams.append(chunk[0].index)
        frames += chunk
    tail = sampler.flush()
    if tail and frames:
        seams.append(tail[0].index)
    frames += tail
    return collect_frames(frames, seams)


def collect_frames(frames: list[PoseFrame], seams: list[int]) -> OfflineResult:
    """A clip's published frames as arrays (shared with the batched evaluation)."""
    local = np.stack([f.local_rot for f in frames])
    return OfflineResult(
        local_rot=local,
        root=np.stack([f.root_translation for f in frames]),
        joints=np.stack([f.joints for f in frames]),
        rot6d=matrix_to_rot6d(torch.from_numpy(local)).reshape(len(frames), -1).numpy(),
        seams=seams,
    )


__all__ = [
    "BatchKey",
    "OfflineResult",
    "PoseFrame",
    "SceneFeatureCache",
    "StreamingSampler",
    "WindowRequest",
    "WindowResult",
    "WindowRun",
    "publish_window",
    "run_offline",
    "sample_batch",
    "window_seed",
]
