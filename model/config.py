"""Typed configuration in three parts: `ModelConfig` (the architecture, fixed with the
weights), `SamplerConfig` (how windows are sampled: evaluation, sessions and the service may
change it) and `TrainConfig` (how the weights were trained, kept with the run). A `RunConfig`
holds the three: `paper()` has the paper's sizes (for GPUs), `realtime()` the shipped model's,
`tiny()` test sizes; `recipes/` stage each shipped run. `to_dict`/`from_dict` round-trip through
JSON, and `from_dict` names the offending key on bad input, so a checkpoint's config is trusted or
refused; `with_overrides` applies `KEY=VALUE` settings to any of them.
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


@dataclass
class DiffusionConfig:
    timesteps: int = 1000  # T for training
    schedule: Literal["cosine", "linear"] = "cosine"


@dataclass
class BaselineConfig:
    """AvatarPoser-style direct regressor, for comparison."""

    d_model: int = 256
    n_layers: int = 3
    n_heads: int = 8
    ff_dim: int = 1024
    dropout: float = 0.1


@dataclass
class ModelConfig:
    """The architecture: what the weights are, stored in every checkpoint and fixed with them."""

    name: str = "paper"
    window: int = 120  # N frames at fps
    fps: float = 30.0
    use_scene: bool = True
    use_pae: bool = True
    prior: PriorConfig = field(default_factory=PriorConfig)
    pae: PaeConfig = field(default_factory=PaeConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the field when the architecture cannot be built."""
        if self.window < 2:
            raise ValueError(f"window must be >= 2, got {self.window}")
        if self.diffusion.timesteps < 2:
            raise ValueError(f"diffusion.timesteps must be >= 2, got {self.diffusion.timesteps}")
        for part in ("prior", "denoiser", "baseline"):
            sub = getattr(self, part)
            if sub.d_model % sub.n_heads:
                raise ValueError(f"{part}.d_model must be divisible by {part}.n_heads")
        if self.pae.kernel % 2 == 0:
            raise ValueError(f"pae.kernel must be odd, got {self.pae.kernel}")


@dataclass(frozen=True)
class GuidanceConfig:
    penetration: bool = True
    k: int = 4
    radius: float = 0.02
    alpha: float = 0.1
    phase: bool = True
    beta: float = 0.01
    eta: float = 1.0


@dataclass(frozen=True)
class SamplerConfig:
    """How windows are sampled from trained weights: what an evaluation's `--set`, a session's
    request and the service's settings may change without retraining. Frozen, so that windows
    sampled alike can be batched by it."""

    stride: int = 10  # frames published per window run
    steps: int = 10  # K respaced sampling steps
    t_start: int = 400  # jump-start: the prior's sample taken as x at this t (< timesteps)
    # True: the prior's sample is first noised to t_start (SDEdit-style); False: x_{t_start} is
    # the sample itself, as Algorithm 1 writes it (x_T := x̃).
    noise_init: bool = True
    # Jump-start from the prior; false: plain diffusion from Gaussian noise at the last step.
    use_prior: bool = True
    # z ~ N(0, τ² I). 1 samples the prior as trained; 0 decodes the mean latent, the prior's
    # single most likely motion for the signal (lower error, no sampling spread).
    temperature: float = 1.0
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    # Measure the window's heights from the scene's floor (Scene.floor_height), not world y = 0:
    # the tracking world and the scene may sit at any height, together. Models without the
    # scene always use world y = 0.
    floor_anchor: bool = True
    cache_region: float = 0.25  # re-encode the scene once the head leaves a cell this size (m)
    # Published poses: each arm bent and swung so its wrist lands on its tracker (model.arm_ik).
    align_hands: bool = True
    # Published poses: no knee, ankle or toe under the ground, a planted foot held still
    # (model.foot_align).
    align_feet: bool = True

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if self.t_start < 1:
            raise ValueError(f"t_start must be >= 1, got {self.t_start}")
        if not 1 <= self.steps <= self.t_start:
            raise ValueError(f"steps must be in [1, t_start={self.t_start}], got {self.steps}")
        if self.temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {self.temperature}")
        if self.cache_region <= 0:
            raise ValueError(f"cache_region must be > 0, got {self.cache_region}")

    @property
    def guided(self) -> bool:
        """Whether any guidance loss is on (the penetration one also needs the scene's points)."""
        return self.guidance.penetration or self.guidance.phase

    def unguided(self) -> SamplerConfig:
        return dataclasses.replace(
            self, guidance=dataclasses.replace(self.guidance, penetration=False, phase=False)
        )

    def check_for(self, model: ModelConfig) -> None:
        """Raise ValueError when these settings cannot sample `model`."""
        if self.stride > model.window:
            raise ValueError(f"stride must be in [1, window={model.window}], got {self.stride}")
        if self.t_start >= model.diffusion.timesteps:
            raise ValueError(
                f"t_start must be in (0, {model.diffusion.timesteps}), got {self.t_start}"
            )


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
    # Denoiser windows whose input is what the sampler feeds it: the prior's sample at the
    # sampler's t_start (noised there when noise_init), not the noised ground truth. The
    # denoiser then learns to correct the prior's errors. 0: none, as in the paper.
    prior_input: float = 0.0
    # Training windows drawn as the streaming sampler's cold start sees them: this fraction keeps
    # k ~ U[1, N-1] real frames at its end, the frames before repeating the first of them and
    # masked (the sampler pads so for a stream's first N-1 frames). Training's own padding only
    # comes from clips shorter than the window, with k >= min_frames. 0: none, as in the paper.
    cold_start: float = 0.0
    # The last `cooldown` steps of each part's run take the learning rate linearly down to
    # lr / cooldown at its final step (0: constant after warm-up). The schedule reads the run's
    # total steps, so a run resumed with another --steps moves its cool-down with it.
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

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name in ("t_focus", "prior_input", "cold_start", "mirror"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"train.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.cooldown < 0:
            raise ValueError(f"train.cooldown must be >= 0 steps, got {self.cooldown}")
        if self.t_focus_max <= 0:
            raise ValueError(f"train.t_focus_max must be > 0, got {self.t_focus_max}")
        for name in ("body_scale", "speed"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not 0.0 < lo <= hi:
                raise ValueError(
                    f"train.{name}_min/max must satisfy 0 < min <= max, got {lo}, {hi}"
                )
        for name in ("tracker_pos_noise_m", "tracker_rot_noise_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.tracker_dropout < 1.0:
            raise ValueError(f"train.tracker_dropout must be in [0, 1), got {self.tracker_dropout}")


@dataclass
class RunConfig:
    """A run's three configs: what a preset or recipe names and a checkpoint stores. The
    sampler section is the checkpoint's sampling defaults; the train section is the record of
    how its weights were trained."""

    model: ModelConfig = field(default_factory=ModelConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.model.validate()
        self.train.validate()
        self.sampler.check_for(self.model)
        if self.train.t_focus_max >= self.model.diffusion.timesteps:
            raise ValueError(
                f"train.t_focus_max must be in (0, {self.model.diffusion.timesteps}), "
                f"got {self.train.t_focus_max}"
            )

    @property
    def name(self) -> str:
        return self.model.name

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        return from_dict(cls, data, "config")


T = TypeVar("T")


def with_overrides(cfg: T, pairs: Sequence[str]) -> T:
    """`cfg` (any of the configs here) with `KEY=VALUE` settings applied: `stride=1` or
    `guidance.phase=false` on a `SamplerConfig`, `model.use_scene=false` or `train.lr=3e-4` on a
    `RunConfig`. The one override mechanism of train, evaluate and serve.

    Values are JSON (true/false, numbers, "strings"; on/off too; a bare word is taken as a
    string), checked against the field's type like a config file.
    """
    return with_values(cfg, parse_pairs(pairs))


def parse_pairs(pairs: Sequence[str]) -> dict[str, Any]:
    """`["stride=1", "guidance.phase=off"]` → {"stride": 1, "guidance.phase": False}."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or not key:
            raise ValueError(f"override {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = _WORDS.get(raw.lower(), raw)
    return out


def with_values(cfg: T, values: dict[str, Any]) -> T:
    """`cfg` with the dotted keys of `values` set, checked like a config file; an unknown key
    is an error naming the settings there are."""
    data = dataclasses.asdict(cfg)  # type: ignore[call-overload]
    for key, value in values.items():
        *parents, leaf = key.split(".")
        node = data
        for name in parents:
            child = node.get(name)
            if not isinstance(child, dict):
                raise ValueError(f"override {key!r}: no section {name!r}")
            node = child
        if leaf not in node or isinstance(node[leaf], dict):
            known = ", ".join(k if not isinstance(v, dict) else f"{k}.…" for k, v in node.items())
            raise ValueError(f"override {key!r}: no setting {leaf!r} (settings here: {known})")
        node[leaf] = value
    return from_dict(type(cfg), data, "override")


_WORDS = {"on": True, "off": False}


def setting_keys(cfg: Any) -> list[str]:
    """The dotted keys of a config's settings (what `with_overrides` accepts)."""
    out: list[str] = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += [f"{f.name}.{k}" for k in setting_keys(value)]
        else:
            out.append(f.name)
    return out


def from_dict(cls: type[T], data: Any, where: str) -> T:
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
        return from_dict(hint, value, where)  # type: ignore[arg-type]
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


def paper() -> RunConfig:
    """The paper's sizes: d 256, 9-layer VAE, denoiser 256 x 8 layers x 4 heads, ff 1024, GELU."""
    return RunConfig(ModelConfig(name="paper"))


def realtime() -> RunConfig:
    """Small widths for two CPU cores; the sampling of the shipped checkpoint (one step from the
    prior's mean sample, penetration guidance only); the training that `recipes/` stages."""
    return RunConfig(
        ModelConfig(
            name="realtime",
            prior=PriorConfig(d_model=128, enc_layers=3, dec_layers=3, ff_dim=512, latent_dim=128),
            pae=PaeConfig(channels=6, hidden=32, kernel=25),
            denoiser=DenoiserConfig(d_model=128, n_layers=4, n_heads=4, ff_dim=512),
            scene=SceneConfig(out_dim=128, n_points=1024),
            baseline=BaselineConfig(d_model=128, n_layers=4, n_heads=4, ff_dim=512),
        ),
        SamplerConfig(
            stride=10,
            steps=1,
            t_start=40,
            noise_init=False,
            temperature=0.0,
            guidance=GuidanceConfig(phase=False),
        ),
        TrainConfig(
            steps_pae=1000,
            steps_prior=1500,
            steps_denoiser=2500,
            steps_baseline=2500,
            t_focus=0.5,
            t_focus_max=100,
            prior_input=0.5,
            cold_start=0.5,
            cooldown=600,
        ),
    )


def tiny() -> RunConfig:
    """Test sizes (d 32, 1 layer, short window): for unit tests only."""
    return RunConfig(
        ModelConfig(
            name="tiny",
            window=16,
            prior=PriorConfig(d_model=32, enc_layers=1, dec_layers=1, ff_dim=64, latent_dim=16),
            pae=PaeConfig(channels=3, hidden=8, kernel=5),
            denoiser=DenoiserConfig(d_model=32, n_layers=1, n_heads=2, ff_dim=64, dropout=0.0),
            scene=SceneConfig(out_dim=32, n_points=128),
            diffusion=DiffusionConfig(timesteps=100),
            baseline=BaselineConfig(d_model=32, n_layers=1, n_heads=2, ff_dim=64),
        ),
        SamplerConfig(stride=4, steps=3, t_start=40),
        TrainConfig(batch_size=4, steps_pae=10, steps_prior=10, steps_denoiser=10, t_focus_max=40),
    )


CONFIGS = {"paper": paper, "realtime": realtime, "tiny": tiny}


def get_config(name: str) -> RunConfig:
    try:
        return CONFIGS[name]()
    except KeyError:
        raise ValueError(f"unknown config {name!r}; expected one of {sorted(CONFIGS)}") from None
