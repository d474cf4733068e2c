"""Typed configuration of the S²Fusion model, its sampler and its training.

One `S2FusionConfig` holds every part; `paper()` has the sizes of the paper (for GPUs) and
`realtime()` small ones for two CPU cores. `to_dict`/`from_dict` round-trip through JSON, and
`from_dict` names the offending key on bad input, so a checkpoint's config is trusted or refused.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar, get_type_hints

FEATURE_DIM = 54  # 3 trackers x (rot6d 6 | rotvel6d 6 | pos 3 | vel 3)
MOTION_DIM = 132  # 22 joints x 6D, joint 0 global


@dataclass
class PriorConfig:
    """Conditional VAE: encoder over [motion ‖ condition] tokens, decoder from z + condition."""

    d_model: int = 256
    enc_layers: int = 9
    dec_layers: int = 9
    n_heads: int = 4
    ff_dim: int = 1024
    dropout: float = 0.1
    activation: Literal["gelu", "relu"] = "gelu"
    latent_dim: int = 256
    # Inference: z ~ N(0, τ² I). 1 samples the prior as trained; 0 decodes the mean latent, the
    # prior's single most likely motion for the signal (lower error, no sampling spread).
    temperature: float = 1.0


@dataclass
class PaeConfig:
    """Periodic autoencoder (DeepPhase) over the 54-d tracker signal."""

    channels: int = 6  # h latent periodic channels
    hidden: int = 64  # intermediate conv channels
    kernel: int = 25  # temporal kernel (odd)


@dataclass
class DenoiserConfig:
    d_model: int = 256
    n_layers: int = 8
    n_heads: int = 4
    ff_dim: int = 1024
    dropout: float = 0.1
    activation: Literal["gelu", "relu"] = "gelu"


@dataclass
class SceneConfig:
    """Scene crop around the head (world metres) and the encoder's sizes."""

    out_dim: int = 256
    n_points: int = 4096
    half_width: float = 1.0  # ±1 m horizontally around the head
    below: float = 2.0  # down to 2 m below the head, so the floor is inside
    above: float = 0.2
    cache_region: float = 0.25  # re-encode once the head leaves a cell of this size (m)
    # Measure the window's heights from the scene's floor (Scene.floor_height), not world y = 0:
    # the tracking world and the scene may sit at any height, together. Models without the
    # scene (use_scene false) always use world y = 0.
    floor_anchor: bool = True


@dataclass
class DiffusionConfig:
    timesteps: int = 1000  # T for training
    schedule: Literal["cosine", "linear"] = "cosine"
    steps: int = 10  # K respaced sampling steps
    t_start: int = 400  # jump-start: the prior's sample taken as x at this t (< timesteps)
    # True: the prior's sample is first noised to t_start (SDEdit-style); False: x_{t_start} is
    # the sample itself, as Algorithm 1 writes it (x_T := x̃).
    noise_init: bool = True
    # > 0: x̂₀ = c·x̃ + (1 − c)·G, the denoiser's estimate G fused with the observation
    # x̃ = x_t/√ᾱ_t (noise σ_t) by c = s²/(s² + σ_t²), s this typical error of G (rot6d units);
    # it keeps the prior's information when the denoiser itself ignores x_t. 0: x̂₀ = G.
    fusion_sigma: float = 0.0
    # True: diffuse the motion standardised per dimension ((m − μ)/σ, training-window statistics
    # stored in the checkpoint), so that the schedule's noise is measured against each
    # dimension's spread (half of the rot6d dimensions vary by less than σ_40). False: raw rot6d.
    standardize: bool = False


@dataclass
class GuidanceConfig:
    penetration: bool = True
    k: int = 4
    radius: float = 0.02
    alpha: float = 0.1
    phase: bool = True
    beta: float = 0.01
    eta: float = 1.0


@dataclass
class BaselineConfig:
    """AvatarPoser-style direct regressor, for comparison."""

    d_model: int = 256
    n_layers: int = 3
    n_heads: int = 8
    ff_dim: int = 1024
    dropout: float = 0.1


@dataclass
class TrainConfig:
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 64
    grad_clip: float = 1.0
    steps_pae: int = 2000
    steps_prior: int = 20000
    steps_denoiser: int = 40000
    steps_baseline: int = 20000
    w_kl: float = 0.002
    w_rec: float = 1.0
    w_fk: float = 0.5  # prior's FK geometric loss
    w_simple: float = 1.0
    w_fk_denoiser: float = 1.0  # paper eq. (10): L_simple + L_geometric
    # Denoiser timesteps: this fraction drawn from [0, t_focus_max] (around the jump-start the
    # sampler uses), the rest from [0, timesteps). 0: uniform, as in the paper.
    t_focus: float = 0.0
    t_focus_max: int = 200
    # Denoiser windows whose input is what the sampler feeds it: the prior's sample at
    # diffusion.t_start (noised there when noise_init), not the noised ground truth. The denoiser
    # then learns to correct the prior's errors. 0: none, as in the paper.
    prior_input: float = 0.0
    # Training windows drawn as the streaming sampler's cold start sees them: this fraction keeps
    # k ~ U[1, N-1] real frames at its end, the frames before repeating the first of them and
    # masked (the sampler pads so for a stream's first N-1 frames). Training's own padding only
    # comes from clips shorter than the window, with k >= min_frames. 0: none, as in the paper.
    cold_start: float = 0.0
    # The last `cooldown` steps of each part's run take the learning rate linearly down to
    # lr / cooldown at its final step (0: constant after warm-up, as before). The schedule reads
    # the run's total steps, so a run resumed with another --steps moves its cool-down with it.
    cooldown: int = 0
    # Augmentations of training windows (model.augment; all off by default, and validation
    # windows are never augmented): the probability a window is mirrored left-right; the body
    # scale s ~ U[min, max] (bones and root path); the playback speed, log-uniform in [min, max];
    # tracker position noise (m per axis), rotation noise (deg per axis, in the tracker's frame)
    # and dropout (a lost sample holds the previous one), as `s2stream data to-recording` has them.
    mirror: float = 0.0
    body_scale_min: float = 1.0
    body_scale_max: float = 1.0
    speed_min: float = 1.0
    speed_max: float = 1.0
    tracker_pos_noise_m: float = 0.0
    tracker_rot_noise_deg: float = 0.0
    tracker_dropout: float = 0.0
    seed: int = 0


@dataclass
class S2FusionConfig:
    name: str = "paper"
    window: int = 120  # N frames at fps
    stride: int = 10  # frames published per sampler run
    fps: float = 30.0
    remove_yaw: bool = False  # normalise the window's head yaw away (then rotate back)
    use_prior: bool = True  # jump-start from the prior; else from Gaussian noise at t_start
    use_scene: bool = True
    use_pae: bool = True
    # Published poses: each arm bent and swung so its wrist lands on its tracker (model.arm_ik).
    align_hands: bool = True
    # Published poses: no knee, ankle or toe under the ground, a planted foot held still
    # (model.foot_align). Configs saved before it lack the key: loading gives the default.
    align_feet: bool = True
    prior: PriorConfig = field(default_factory=PriorConfig)
    pae: PaeConfig = field(default_factory=PaeConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field when the configuration cannot work."""
        if self.window < 2:
            raise ValueError(f"window must be >= 2, got {self.window}")
        if not 1 <= self.stride <= self.window:
            raise ValueError(f"stride must be in [1, window={self.window}], got {self.stride}")
        d = self.diffusion
        if not 0 < d.t_start < d.timesteps:
            raise ValueError(f"diffusion.t_start must be in (0, {d.timesteps}), got {d.t_start}")
        if not 1 <= d.steps <= d.t_start:
            raise ValueError(f"diffusion.steps must be in [1, t_start={d.t_start}], got {d.steps}")
        if d.fusion_sigma < 0:
            raise ValueError(f"diffusion.fusion_sigma must be >= 0, got {d.fusion_sigma}")
        if self.prior.temperature < 0:
            raise ValueError(f"prior.temperature must be >= 0, got {self.prior.temperature}")
        for part in ("prior", "denoiser", "baseline"):
            sub = getattr(self, part)
            if sub.d_model % sub.n_heads:
                raise ValueError(f"{part}.d_model must be divisible by {part}.n_heads")
        tr = self.train
        if not 0.0 <= tr.t_focus <= 1.0:
            raise ValueError(f"train.t_focus must be in [0, 1], got {tr.t_focus}")
        if not 0.0 <= tr.prior_input <= 1.0:
            raise ValueError(f"train.prior_input must be in [0, 1], got {tr.prior_input}")
        if not 0.0 <= tr.cold_start <= 1.0:
            raise ValueError(f"train.cold_start must be in [0, 1], got {tr.cold_start}")
        if tr.cooldown < 0:
            raise ValueError(f"train.cooldown must be >= 0 steps, got {tr.cooldown}")
        _validate_augmentation(tr)
        if not 0 < tr.t_focus_max < d.timesteps:
            raise ValueError(
                f"train.t_focus_max must be in (0, {d.timesteps}), got {tr.t_focus_max}"
            )
        if self.pae.kernel % 2 == 0:
            raise ValueError(f"pae.kernel must be odd, got {self.pae.kernel}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> S2FusionConfig:
        return _build(cls, data, "config")


def _validate_augmentation(tr: TrainConfig) -> None:
    if not 0.0 <= tr.mirror <= 1.0:
        raise ValueError(f"train.mirror must be in [0, 1], got {tr.mirror}")
    for name in ("body_scale", "speed"):
        lo, hi = getattr(tr, f"{name}_min"), getattr(tr, f"{name}_max")
        if not 0.0 < lo <= hi:
            raise ValueError(f"train.{name}_min/max must satisfy 0 < min <= max, got {lo}, {hi}")
    for name in ("tracker_pos_noise_m", "tracker_rot_noise_deg"):
        if getattr(tr, name) < 0:
            raise ValueError(f"train.{name} must be >= 0, got {getattr(tr, name)}")
    if not 0.0 <= tr.tracker_dropout < 1.0:
        raise ValueError(f"train.tracker_dropout must be in [0, 1), got {tr.tracker_dropout}")


T = TypeVar("T")


def with_overrides(cfg: S2FusionConfig, pairs: Sequence[str]) -> S2FusionConfig:
    """`cfg` with `KEY=VALUE` settings applied, e.g. `use_scene=false`, `guidance.beta=0.02`.

    Values are JSON (true/false, numbers, "strings"; a bare word is taken as a string), checked
    against the field's type like a config file.
    """
    data = cfg.to_dict()
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"config override {pair!r}: expected KEY=VALUE")
        *parents, leaf = key.split(".")
        node = data
        for name in parents:
            child = node.get(name)
            if not isinstance(child, dict):
                raise ValueError(f"config override {pair!r}: no section {name!r}")
            node = child
        if leaf not in node or isinstance(node[leaf], dict):
            raise ValueError(f"config override {pair!r}: no setting {key!r}")
        try:
            node[leaf] = json.loads(raw)
        except json.JSONDecodeError:
            node[leaf] = raw
    return S2FusionConfig.from_dict(data)


def _build(cls: type[T], data: Any, where: str) -> T:
    """Instantiate dataclass `cls` from a plain dict, checking keys and value types."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        kwargs[key] = _convert(hints[key], value, f"{where}.{key}")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from exc


def _convert(hint: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)  # type: ignore[arg-type]
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected a boolean, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    choices = getattr(hint, "__args__", None)
    if choices is not None and value not in choices:  # a Literal
        raise ValueError(f"{where}: expected one of {list(choices)}, got {value!r}")
    return value


def paper() -> S2FusionConfig:
    """The paper's sizes: d 256, 9-layer VAE, denoiser 256 x 8 layers x 4 heads, ff 1024, GELU."""
    return S2FusionConfig(name="paper")


def realtime() -> S2FusionConfig:
    """Small widths, few steps: one session inside its 30 Hz frame budget on two CPU cores."""
    return S2FusionConfig(
        name="realtime",
        stride=10,
        # τ = 0: the mean latent. On the shipped model τ barely moves MPJPE (72.8 → 72.6 mm on
        # ten validation clips) but a fresh z per window made the stream jitter (7.3 → 2.1).
        prior=PriorConfig(
            d_model=128, enc_layers=3, dec_layers=3, ff_dim=512, latent_dim=128, temperature=0.0
        ),
        pae=PaeConfig(channels=6, hidden=32, kernel=25),
        denoiser=DenoiserConfig(d_model=128, n_layers=4, n_heads=4, ff_dim=512),
        scene=SceneConfig(out_dim=128, n_points=1024),
        # One step from the prior's own sample (x_40 := x̃, not noised again), fused with the
        # denoiser's estimate: trained on two CPU cores, the denoiser ignores x_t, and noising
        # the prior's sample first only destroyed its information (research/denoiser_probe.py).
        # σ_40 ≈ 0.075 is the prior's rms rot6d error on validation windows, 0.09 the denoiser's.
        diffusion=DiffusionConfig(steps=1, t_start=40, noise_init=False, fusion_sigma=0.09),
        # 4 layers: 0.82 M parameters, close to the denoiser's 0.88 M (a fair comparison).
        baseline=BaselineConfig(d_model=128, n_layers=4, n_heads=4, ff_dim=512),
        # What the shipped checkpoint got on this machine's CPU (docs/training.md): the
        # denoiser's steps 601–1600 drew half of their timesteps from [0, 100].
        train=TrainConfig(
            steps_pae=1000,
            steps_prior=1500,
            steps_denoiser=1600,
            steps_baseline=1600,
            t_focus=0.5,
            t_focus_max=100,
        ),
    )


def tiny() -> S2FusionConfig:
    """Test sizes (d 32, 1 layer, short window): for unit tests only."""
    return S2FusionConfig(
        name="tiny",
        window=16,
        stride=4,
        prior=PriorConfig(d_model=32, enc_layers=1, dec_layers=1, ff_dim=64, latent_dim=16),
        pae=PaeConfig(channels=3, hidden=8, kernel=5),
        denoiser=DenoiserConfig(d_model=32, n_layers=1, n_heads=2, ff_dim=64, dropout=0.0),
        scene=SceneConfig(out_dim=32, n_points=128),
        diffusion=DiffusionConfig(timesteps=100, steps=3, t_start=40),
        baseline=BaselineConfig(d_model=32, n_layers=1, n_heads=2, ff_dim=64),
        train=TrainConfig(
            batch_size=4, steps_pae=10, steps_prior=10, steps_denoiser=10, t_focus_max=40
        ),
    )


CONFIGS = {"paper": paper, "realtime": realtime, "tiny": tiny}


def get_config(name: str) -> S2FusionConfig:
    try:
        return CONFIGS[name]()
    except KeyError:
        raise ValueError(f"unknown config {name!r}; expected one of {sorted(CONFIGS)}") from None
