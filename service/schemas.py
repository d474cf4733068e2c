"""Request bodies of the REST API (pydantic: a bad field is a 422 naming it)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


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
    record: bool = False
    name: str = Field(default="", max_length=200)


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
