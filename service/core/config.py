"""`Settings`: every knob of the service, from (lowest to highest) defaults, a config file,
`S2STREAM_*` environment variables, then explicit arguments (the CLI's flags).

The config file is TOML or JSON with the same keys as the fields (`S2STREAM_CONFIG` or `serve
--config` names it); an unknown key is an error naming the file, so a typo never passes silently.
"""

from __future__ import annotations

import ipaddress
import json
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from model.config import SamplerConfig, with_values

LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")
SERVICE_SAMPLER: dict[str, Any] = {
    "stride": 1,
    "steps": 1,
    "guidance.penetration": False,
    "guidance.phase": False,
}
ROOT = Path(__file__).resolve().parents[2]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="S2STREAM_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    # Tokens per role (docs/protocol.md §2). With none set the service is open, which `serve`
    # allows only on a loopback bind; `dev_open_loopback=False` closes even loopback without a
    # token.
    ingest_token: str | None = None
    subscribe_token: str | None = None
    admin_token: str | None = None
    dev_open_loopback: bool = True
    # Model: a checkpoint file; else checkpoints/s2fusion.pt; else refuse unless `untrained`.
    checkpoint: Path | None = None
    checkpoint_dir: Path = ROOT / "checkpoints"
    untrained: bool = False
    untrained_config: str = "realtime"
    seed: int = 0
    # Where uploads and recordings live (outside the source tree by default).
    data_dir: Path = Field(default_factory=lambda: _state_dir() / "s2stream")
    # Limits.
    max_sessions: int = Field(default=16, ge=1)
    max_message_bytes: int = Field(default=64 * 1024, ge=256)
    max_upload_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    max_request_bytes: int = Field(default=256 * 1024, ge=1024)
    # Ingest messages per second each ingest socket may send (token bucket, a quarter second of
    # burst); the excess is dropped unparsed and counted (docs/protocol.md "Ingest").
    ingest_max_rate_hz: float = Field(default=480.0, gt=0, le=100_000)
    # WebSocket permessage-deflate. Off: pose frames are floats that barely compress, and each
    # subscriber's copy is compressed on its own (an eighth of the service's CPU at 8 sessions with
    # 4 subscribers each, docs/service.md).
    ws_compression: bool = False
    # Hub: per-subscriber queue (latest frame wins past it) and the resume buffer.
    subscriber_queue: int = Field(default=8, ge=1)
    resume_frames: int = Field(default=300, ge=0)
    # The service's sampling: `SamplerConfig` settings (model/config.py) by dotted key, over the
    # checkpoint's own; a session's request may change stride, steps and guidance again. Stride 1
    # publishes every frame as soon as it is assembled; one respaced step without guidance keeps
    # one window inside the 33 ms frame budget on two CPU cores (bench/latency.py). These are the
    # settings of the model card's "streaming (service)" row.
    sampler: dict[str, Any] = Field(default_factory=lambda: dict(SERVICE_SAMPLER))
    # A session told nothing of the user's size (no create body, no calibration) estimates it
    # from the standing head height (model.body_scale); false: the model's own body.
    body_estimate: bool = True
    # Worker: frames a session may have waiting for the model before the oldest are dropped.
    max_model_backlog: int = Field(default=40, ge=1)
    # The model backend and its runtime (docs/service.md "Model worker"): worker threads, torch
    # intra-op threads in each (None: torch's default), how the networks run (model.runtime).
    model_backend: Literal["inprocess", "process", "ray"] = "process"
    model_runtime: Literal["torch", "compile", "onnx", "int8"] = "onnx"
    # Exported graphs of the runtime, by weights hash: shared by every service of this user, so
    # a restart (or another data_dir) does not export again.
    model_cache_dir: Path = Field(default_factory=lambda: _cache_dir() / "s2stream" / "runtime")
    model_workers: int = Field(default=1, ge=1, le=64)
    model_threads: int | None = Field(default=1, ge=1)
    # The Ray Serve backend (docs/ops.md "Scaling out with Ray Serve"): the cluster (None:
    # RAY_ADDRESS, else a local Ray), the Serve application (gateways naming one share it), its
    # replicas and what each asks of the cluster (fractional, so a replacement fits a small
    # machine), the gateway calls a replica merges into one batch and how long it waits for them,
    # and how long a window is retried after a replica fault before sessions are told the model
    # is unavailable.
    ray_address: str | None = None
    ray_app: str = Field(default="s2stream", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    ray_replicas: int = Field(default=1, ge=1, le=1024)
    ray_replica_cpus: float = Field(default=0.5, gt=0, le=256)
    ray_replica_gpus: float = Field(default=0.0, ge=0, le=16)
    ray_batch_calls: int = Field(default=1, ge=1, le=256)
    ray_batch_wait_ms: float = Field(default=2.0, ge=0, le=1000)
    ray_retry_s: float = Field(default=10.0, gt=0, le=600)
    # Most session windows in one backend call (1: every window on its own).
    max_batch: int = Field(default=4, ge=1)
    # Bounded latency: a session's budget (t_capture → publish) and the largest stride it may be
    # raised to when the model cannot keep up.
    latency_budget_ms: float = Field(default=100.0, gt=0, le=10_000)
    max_adaptive_stride: int = Field(default=4, ge=1, le=119)
    # Assembler timing (ms): hold a silent tracker, then mark it lost.
    hold_ms: int = Field(default=100, ge=0)
    lost_ms: int = Field(default=500, ge=1)
    tick_ms: int = Field(default=20, ge=1)
    # Scene point count for uploads (surface samples of meshes; larger point clouds are
    # subsampled to it).
    scene_points: int = Field(default=100_000, ge=1000)
    # Resource guards for admin inputs (docs/service.md "Settings"): the most bytes an uploaded
    # npz's arrays may expand to (checked from the .npy headers before anything is loaded), and
    # the folders that server-side paths in a request (replay files, a scene, a checkpoint) must
    # lie in. None: the shipped assets/, checkpoint_dir and data_dir.
    max_scene_array_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    allowed_paths: list[Path] | None = None
    # Kernel send buffer of each connection (0: the OS default, which autotunes to megabytes on
    # loopback). Small keeps a slow client's backlog in its bounded queue, where frames are
    # dropped and counted, instead of seconds of stale frames in the kernel.
    send_buffer_bytes: int = Field(default=64 * 1024, ge=0)
    # Hosts a session's OSC outputs (VMC, VRChat) may send to, as written in the request: an
    # output is a UDP sender the API can aim anywhere, so only loopback unless listed here.
    output_hosts: list[str] = Field(default_factory=lambda: list(LOOPBACK_HOSTS))
    tls_certfile: Path | None = None
    tls_keyfile: Path | None = None
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    # One JSON object per log line (for log shippers); records carry the session id either way.
    log_json: bool = False
    # Browser origins (docs/service.md "Auth, origins and body limits") a WebSocket handshake or a
    # state-changing request carrying `Origin` must come from. None: the service's own origins
    # (its loopback names on `port`), enforced in dev mode only; a list is enforced with tokens too.
    allowed_origins: list[str] | None = None

    @field_validator("sampler")
    @classmethod
    def _sampler_settings(cls, v: dict[str, Any]) -> dict[str, Any]:
        with_values(SamplerConfig(), v)  # unknown keys and bad values fail here, named
        return v

    @field_validator("ingest_token", "subscribe_token", "admin_token")
    @classmethod
    def _token_not_blank(cls, v: str | None) -> str | None:
        if v is not None and len(v.strip()) < 8:
            raise ValueError("a token must have at least 8 characters")
        return v

    @property
    def has_tokens(self) -> bool:
        return any((self.ingest_token, self.subscribe_token, self.admin_token))

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "recordings"

    @property
    def scenes_dir(self) -> Path:
        return self.data_dir / "scenes"

    @property
    def path_roots(self) -> list[Path]:
        """The folders request paths must lie in (`allowed_paths`, else the defaults)."""
        if self.allowed_paths is not None:
            return list(self.allowed_paths)
        return [ROOT / "assets", self.checkpoint_dir, self.data_dir]

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, _FileSource(settings_cls))


class _FileSource(PydanticBaseSettingsSource):
    """The config file named by `S2STREAM_CONFIG` (set by `load_settings(config=…)`)."""

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        import os

        path = os.environ.get("S2STREAM_CONFIG")
        return read_config_file(Path(path)) if path else {}


def _cache_dir() -> Path:
    import os

    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")


def _state_dir() -> Path:
    import os

    return Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")


def read_config_file(path: Path) -> dict[str, Any]:
    """Keys of a TOML (or .json) config file; errors name the file."""
    if not path.is_file():
        raise ValueError(f"{path}: no such config file")
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: not valid {path.suffix.lstrip('.') or 'toml'}: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the config must be a table of keys")
    unknown = sorted(set(data) - set(Settings.model_fields) - {"config"})
    if unknown:
        raise ValueError(
            f"{path}: unknown key(s) {unknown}; accepted: {', '.join(Settings.model_fields)}"
        )
    data.pop("config", None)
    return data


def load_settings(config: Path | None = None, **overrides: Any) -> Settings:
    """Settings from defaults < config file < environment < `overrides` (None values ignored)."""
    import os

    given = {k: v for k, v in overrides.items() if v is not None}
    previous = os.environ.get("S2STREAM_CONFIG")
    if config is not None:
        os.environ["S2STREAM_CONFIG"] = str(config)
    try:
        return Settings(**given)
    except ValidationError as exc:
        where = f"config {config}" if config else "settings"
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ValueError(f"{where}: {loc}: {first['msg']}") from None
    finally:
        if config is not None:
            if previous is None:
                os.environ.pop("S2STREAM_CONFIG", None)
            else:
                os.environ["S2STREAM_CONFIG"] = previous


def is_loopback(host: str) -> bool:
    """A loopback address or `localhost`; not a name that merely starts with "127." (a name
    like 127.attacker.example can resolve anywhere)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
