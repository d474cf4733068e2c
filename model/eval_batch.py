"""Evaluation inference: the settings of a run and many clips' samplers batched in lockstep.

`InferenceSettings` are what an evaluation may change on a loaded checkpoint without retraining:
stride, diffusion steps, guidance, and overrides of any `SamplerConfig` setting (`--set`);
`apply` puts them on the model's sampling defaults. `run_batched` drives one `StreamingSampler`
per clip exactly as `run_offline` does (push frame by frame, run a window whenever `stride`
frames are pending, flush at the end), but steps up to `batch` clips together and puts their due
windows through ONE `sample_batch` call, as the service's worker does. Every clip keeps its own
sampler and seed, so its frames are the ones `run_offline` gives it alone (up to the rounding of
batched matrix products).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.body_scale import BodyScale, StatureEstimator
from model.config import SamplerConfig, with_values
from model.sampler import (
    OfflineResult,
    PoseFrame,
    SceneFeatureCache,
    StreamingSampler,
    WindowModel,
    WindowRequest,
    collect_frames,
    sample_batch,
    with_sampling,
)
from model.scene import Scene


@dataclass(frozen=True)
class InferenceSettings:
    """stride/steps None: the checkpoint's; guidance False turns both losses off; overrides:
    `SamplerConfig` settings by dotted key (`{"align_hands": False, "guidance.phase": True}`)."""

    stride: int | None = None
    steps: int | None = None
    guidance: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)


DEFAULT_SETTINGS = InferenceSettings()


def sampling_for(base: SamplerConfig, settings: InferenceSettings) -> SamplerConfig:
    """`base` with the settings' overrides, then its stride, steps and guidance switch."""
    over = with_values(base, settings.overrides)
    return with_sampling(
        over, stride=settings.stride, steps=settings.steps, guidance=settings.guidance
    )


def apply(model: WindowModel, settings: InferenceSettings) -> dict[str, object]:
    """Put the settings on the model's sampling defaults (checked against the model) and return
    the sampling the run will use, for the report."""
    sampling = sampling_for(model.sampling, settings)
    sampling.check_for(model.cfg)
    model.sampling = sampling
    return resolved(model, settings)


def resolved(model: WindowModel, settings: InferenceSettings) -> dict[str, object]:
    """What a run with `settings` samples with (the model's sampling defaults under them)."""
    sp = sampling_for(model.sampling, settings)
    flat = {k: v for k, v in dataclasses.asdict(sp).items() if k != "guidance"}
    flat.update({f"guidance.{k}": v for k, v in dataclasses.asdict(sp.guidance).items()})
    return {
        **flat,
        "floor_anchor": sp.floor_anchor and model.uses_scene,
        "guidance": settings.guidance,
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
        model, job.scene, sampling_for(model.sampling, settings), seed=seed, body=job.body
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
