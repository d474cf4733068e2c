"""Evaluation inference: the settings of a run and many clips' samplers batched in lockstep.

`InferenceSettings` are what an evaluation may change on a loaded checkpoint without retraining
(stride, diffusion steps, guidance, and the `--set` overrides of the config); `apply` puts them
on the model. `run_batched` drives one `StreamingSampler` per clip exactly as `run_offline` does
(push frame by frame, run a window whenever `stride` frames are pending, flush at the end), but
steps up to `batch` clips together and puts their due windows through ONE `sample_batch` call,
as the service's worker does. Every clip keeps its own sampler and seed, so its frames are
the ones `run_offline` gives it alone (up to the rounding of batched matrix products).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from model.body_scale import BodyScale, StatureEstimator
from model.config import S2FusionConfig
from model.sampler import (
    OfflineResult,
    PoseFrame,
    SceneFeatureCache,
    StreamingSampler,
    WindowModel,
    WindowRequest,
    collect_frames,
    sample_batch,
)
from model.scene import Scene

# `--set KEY=VALUE`: the config fields an evaluation may override (inference-only switches).
OVERRIDE_KEYS = (
    "use_prior",
    "guidance.penetration",
    "guidance.phase",
    "diffusion.steps",
    "stride",
    "scene.floor_anchor",
    "prior.temperature",
    "align_hands",
    "align_feet",
)
_BOOL_WORDS = {"true": True, "on": True, "1": True, "false": False, "off": False, "0": False}


@dataclass(frozen=True)
class InferenceSettings:
    """stride/steps None: the checkpoint config's; guidance False turns both losses off."""

    stride: int | None = None
    steps: int | None = None
    guidance: bool = True
    overrides: dict[str, bool | int | float] = field(default_factory=dict)


DEFAULT_SETTINGS = InferenceSettings()


def parse_overrides(items: Sequence[str]) -> dict[str, bool | int | float]:
    """`["use_prior=false", "stride=30"]` → typed values; unknown keys or bad values: ValueError."""
    out: dict[str, bool | int | float] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or key not in OVERRIDE_KEYS:
            raise ValueError(
                f"--set {item!r}: expected KEY=VALUE with KEY one of {', '.join(OVERRIDE_KEYS)}"
            )
        if key == "prior.temperature":
            try:
                out[key] = float(raw)
            except ValueError:
                raise ValueError(f"--set {item!r}: {key} needs a number") from None
        elif key in ("diffusion.steps", "stride"):
            try:
                out[key] = int(raw)
            except ValueError:
                raise ValueError(f"--set {item!r}: {key} needs an integer") from None
        else:
            if raw.lower() not in _BOOL_WORDS:
                raise ValueError(f"--set {item!r}: {key} needs true/false (or on/off, 1/0)")
            out[key] = _BOOL_WORDS[raw.lower()]
    return out


def apply(model: WindowModel, settings: InferenceSettings) -> dict[str, object]:
    """Put the overrides on `model.cfg` (a replaced, re-validated config) and return the
    settings the run will use, resolved against the config (for the report)."""
    cfg = model.cfg
    o = settings.overrides
    new = dataclasses.replace(
        cfg,
        use_prior=bool(o.get("use_prior", cfg.use_prior)),
        align_hands=bool(o.get("align_hands", cfg.align_hands)),
        align_feet=bool(o.get("align_feet", cfg.align_feet)),
        stride=int(o.get("stride", cfg.stride)),
        guidance=dataclasses.replace(
            cfg.guidance,
            penetration=bool(o.get("guidance.penetration", cfg.guidance.penetration)),
            phase=bool(o.get("guidance.phase", cfg.guidance.phase)),
        ),
        diffusion=dataclasses.replace(
            cfg.diffusion, steps=int(o.get("diffusion.steps", cfg.diffusion.steps))
        ),
        prior=dataclasses.replace(
            cfg.prior, temperature=float(o.get("prior.temperature", cfg.prior.temperature))
        ),
        scene=dataclasses.replace(
            cfg.scene, floor_anchor=bool(o.get("scene.floor_anchor", cfg.scene.floor_anchor))
        ),
    )  # dataclasses.replace runs __post_init__: a bad value fails here, naming the field
    model.cfg = new
    diffusion = getattr(model, "diffusion", None)
    if diffusion is not None:  # S2Fusion's Diffusion keeps its own copy (only `steps` differs)
        diffusion.cfg = new.diffusion
    return resolved(new, settings)


def resolved(cfg: S2FusionConfig, settings: InferenceSettings) -> dict[str, object]:
    stride = cfg.stride if settings.stride is None else settings.stride
    steps = cfg.diffusion.steps if settings.steps is None else settings.steps
    return {
        "stride": stride,
        "steps": steps,
        "guidance": settings.guidance,
        "use_prior": cfg.use_prior,
        "guidance.penetration": cfg.guidance.penetration and settings.guidance,
        "guidance.phase": cfg.guidance.phase and settings.guidance,
        "scene.floor_anchor": cfg.scene.floor_anchor and cfg.use_scene,
        "prior.temperature": cfg.prior.temperature,
        "align_hands": cfg.align_hands,
        "align_feet": cfg.align_feet,
        "overrides": dict(settings.overrides),
    }


@dataclass
class ClipJob:
    """One clip's tracker poses (T, 3, 3) / (T, 3, 4), the scene its sampler crops, and the
    user's size its sampler is told (`StreamingSampler`'s body)."""

    tracker_pos: np.ndarray
    tracker_quat: np.ndarray
    scene: Scene | None
    body: BodyScale | StatureEstimator = field(default_factory=BodyScale)


@dataclass
class _Lane:
    index: int
    job: ClipJob
    sampler: StreamingSampler
    t: int = 0
    frames: list[PoseFrame] = field(default_factory=list)
    seams: list[int] = field(default_factory=list)


def run_batched(
    model: WindowModel,
    jobs: Sequence[ClipJob],
    settings: InferenceSettings = DEFAULT_SETTINGS,
    *,
    seed: int = 0,
    batch: int = 32,
    on_done: Callable[[int, OfflineResult], None] | None = None,
) -> list[OfflineResult]:
    """One `OfflineResult` per job, equal to `run_offline(model, ..., seed=seed)` of that job.

    At most `batch` clips are in flight; each round every one of them advances to its next due
    window and the due windows run as one batch. `on_done(i, result)` fires as clip i finishes.
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    results: list[OfflineResult | None] = [None] * len(jobs)
    cache = SceneFeatureCache(capacity=2 * batch)  # each clip's current crop, as `push` keeps it
    waiting = list(range(len(jobs)))[::-1]
    lanes: list[_Lane] = []
    while waiting or lanes:
        while waiting and len(lanes) < batch:
            i = waiting.pop()
            lanes.append(_Lane(i, jobs[i], _sampler(model, jobs[i], settings, seed)))
        due = [(lane, req) for lane in lanes if (req := _advance(lane)) is not None]
        motions = sample_batch(model, [req for _, req in due], scene_cache=cache)
        for (lane, req), motion in zip(due, motions, strict=True):
            chunk = lane.sampler.finish(req, motion)
            if lane.frames:
                lane.seams.append(chunk[0].index)
            lane.frames += chunk
        for lane in [ln for ln in lanes if _finished(ln)]:
            lanes.remove(lane)
            res = collect_frames(lane.frames, lane.seams)
            results[lane.index] = res
            if on_done is not None:
                on_done(lane.index, res)
    return [r for r in results if r is not None]


def _sampler(
    model: WindowModel, job: ClipJob, settings: InferenceSettings, seed: int
) -> StreamingSampler:
    pos, quat = np.asarray(job.tracker_pos), np.asarray(job.tracker_quat)
    if pos.ndim != 3 or pos.shape[1:] != (3, 3) or quat.shape != (len(pos), 3, 4):
        raise ValueError(f"expected (T, 3, 3) and (T, 3, 4), got {pos.shape} and {quat.shape}")
    if len(pos) == 0:
        raise ValueError("a clip with no frames")
    return StreamingSampler(
        model,
        job.scene,
        seed=seed,
        stride=settings.stride,
        guidance=settings.guidance,
        steps=settings.steps,
        body=job.body,
    )


def _advance(lane: _Lane) -> WindowRequest | None:
    """Add the lane's frames up to its next due window (as `push` would); that window's request,
    or the flush's at the end of the clip, or None when nothing is left to run."""
    s, n = lane.sampler, len(lane.job.tracker_pos)
    while lane.t < n and s.pending < s.stride:
        s.add(lane.job.tracker_pos[lane.t], lane.job.tracker_quat[lane.t])
        lane.t += 1
    return s.prepare()  # pending == stride mid-clip, or the tail (maybe none) at the end


def _finished(lane: _Lane) -> bool:
    return lane.t == len(lane.job.tracker_pos) and lane.sampler.pending == 0
