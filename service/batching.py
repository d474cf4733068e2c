"""Batching for the model worker, on the sampler's public window API (`model.sampler`).

A session's sampler is the streaming sampler itself (`SessionSampler`): the worker queues frames
with `add`, takes a `WindowRequest` from `prepare` when a window is due, and `run_batch` puts the
windows of several sessions that share a `batch_key` through one `sample_batch` (one forward
pass), then publishes each session's frames with its sampler's `finish`. Every window draws its
noise from its own session's generator, so batching does not change what a session publishes.
"""

from __future__ import annotations

from collections.abc import Sequence

from model.sampler import BatchKey, PoseFrame, StreamingSampler, WindowRequest, sample_batch

SessionSampler = StreamingSampler  # the name the service knows it by


def batch_key(sampler: StreamingSampler) -> BatchKey:
    """Sessions whose windows may share a forward pass: same model, steps, guidance, etc."""
    return sampler.batch_key


def run_batch(requests: Sequence[WindowRequest]) -> list[list[PoseFrame]]:
    """One forward pass over the requests' windows; the frames each request's session published."""
    motions = sample_batch(requests)
    return [r.sampler.finish(r, m) for r, m in zip(requests, motions, strict=True)]


__all__ = ["BatchKey", "SessionSampler", "WindowRequest", "batch_key", "run_batch"]
