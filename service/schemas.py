"""Request bodies of the REST API (pydantic: a bad field is a 422 naming it) and the session
states (here, beside the pydantic models, so the responses can use them without importing the
session and everything it runs)."""

from __future__ import annotations

import enum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SessionState(enum.StrEnum):
    """A session's state; the values are the wire's (status objects, events, metrics labels)."""

    STARTING = "starting"
    LIVE = "live"
    DEGRADED = "degraded"  # the source is disconnected (it reconnects) or the model backend away
    TRACKING_LOST = "tracking_lost"  # a tracker is silent past the timeout: nothing is published
    ENDED = "ended"  # a finite source (a replay) is exhausted
    FAILED = "failed"  # an error that cannot recover
    CLOSED = "closed"  # deleted, or the server shut down


class SamplerOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    steps: int | None = Field(
        default=None, ge=1, le=1000, description="respaced diffusion steps (default: settings)"
    )
    stride: int | None = Field(
        default=None, ge=1, description="frames published per window run (default: settings)"
    )
    guidance: bool | None = Field(
        default=None, description="penetration and phase guidance on/off (default: settings)"
    )
    seed: int | None = None
    latency_budget_ms: float | None = Field(
        default=None,
        gt=0,
        le=10_000,
        description="t_capture → publish budget of the adaptive stride (default: settings)",
    )


class BodyOptions(BaseModel):
    """The user's size, as a height or as a scale of the model's body: give exactly one."""

    model_config = ConfigDict(extra="forbid")

    height_m: float | None = Field(default=None, gt=1.0, lt=2.5, description="stature (m)")
    scale: float | None = Field(
        default=None, ge=0.6, le=1.5, description="stature / the model's body stature"
    )

    @model_validator(mode="after")
    def _exactly_one(self) -> BodyOptions:
        if (self.height_m is None) == (self.scale is None):
            raise ValueError("give exactly one of height_m and scale")
        return self


OutputKind = Literal["vmc", "vrchat"]
TrackerPoint = Literal[
    "hip", "chest", "left_foot", "right_foot", "left_knee", "right_knee", "left_elbow",
    "right_elbow",
]  # fmt: skip
# The receivers' usual ports: a VMC marionette listens on 39539, VRChat's OSC input on 9000.
DEFAULT_PORTS: dict[str, int] = {"vmc": 39539, "vrchat": 9000}
# Every frame of the 30 Hz stream.
DEFAULT_RATE_HZ = 30.0
# What VRChat suggests starting with: fewer trackers let its IK make up for tracking errors.
DEFAULT_POINTS: list[TrackerPoint] = ["hip", "chest", "left_foot", "right_foot"]


class OutputSpec(BaseModel):
    """One OSC destination of a session's poses (docs/protocol.md, "Outputs")."""

    model_config = ConfigDict(extra="forbid")

    kind: OutputKind
    host: str = Field(default="127.0.0.1", min_length=1, max_length=253)
    port: int = Field(default=..., ge=1, le=65535, description="default: the kind's usual port")
    rate_hz: float = Field(default=DEFAULT_RATE_HZ, gt=0, le=240, description="most frames/s")
    enabled: bool = True
    points: list[TrackerPoint] | None = Field(
        default=None, max_length=8, description="vrchat: body points, trackers 1..8 in order"
    )

    @model_validator(mode="before")
    @classmethod
    def _kind_defaults(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("kind") in DEFAULT_PORTS:
            data = {"port": DEFAULT_PORTS[data["kind"]], **data}
            if data["kind"] == "vrchat":
                data.setdefault("points", list(DEFAULT_POINTS))
        return data

    @model_validator(mode="after")
    def _points_fit_the_kind(self) -> OutputSpec:
        if self.kind != "vrchat" and self.points is not None:
            raise ValueError("points are for vrchat outputs only")
        if self.points is not None and len(set(self.points)) != len(self.points):
            raise ValueError("points must not repeat")
        return self


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    source: str = Field(
        default=..., min_length=1, max_length=2048, description="tracker source URL"
    )
    scene: str | None = Field(
        default=None, description="scene id (GET /v1/scenes) or a server-side path"
    )
    scene_up_axis: Literal["y", "z"] = "y"
    scene_unit_scale: float = Field(default=1.0, gt=0)
    checkpoint: str | None = None
    sampler: SamplerOptions = Field(default_factory=lambda: SamplerOptions())
    calibration: dict[str, Any] | None = None
    body: BodyOptions | None = Field(
        default=None, description="the user's size (default: the calibration's, else estimated)"
    )
    record: bool = False
    name: str = Field(default="", max_length=200)
    outputs: list[OutputSpec] = Field(default_factory=list, max_length=16)


class CalibrationRequest(BaseModel):
    """Either a stored calibration to apply, or a capture of the last `window_s` of samples."""

    model_config = ConfigDict(extra="forbid")

    calibration: dict[str, Any] | None = None
    pose: Literal["tpose", "apose"] = "tpose"
    height_m: float | None = Field(default=None, gt=0.5, lt=2.8)
    floor_y: float | None = None
    window_s: float = Field(default=1.0, gt=0, le=10)
    recenter: bool = False


class RecordingStart(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.-]{1,100}$")
