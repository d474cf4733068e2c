"""Model worker at stride 1: a backlog goes out in ONE window (the worker catches up instead of
queueing), its frames are stamped in stage order, and the torch thread count is set from the
worker thread."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES
from model.sampler import StreamingSampler as SessionSampler
from service.models import untrained_model
from service.scenes import flat_floor
from service.wire import PublishedFrame
from service.worker import ModelJob, ModelWorker, StridePolicy


def _frame(k: int) -> AssembledFrame:
    pos = np.array([[0.0, 1.6, 0.0], [0.25, 1.0, 0.15], [-0.25, 1.0, 0.15]])
    pos[:, 2] += 0.04 * k
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    now = time.monotonic_ns()
    return AssembledFrame(k, now, now, now, TRACKED_ROLES, pos, quat, np.zeros(3, np.uint8))


def _wait_for(out: list[PublishedFrame], n: int) -> None:
    deadline = time.monotonic() + 60
    while len(out) < n and time.monotonic() < deadline:  # bounded wait for the thread
        time.sleep(0.01)


def test_a_stride_one_backlog_goes_out_in_one_window_stamped_in_stage_order() -> None:
    model = untrained_model("tiny", seed=0)
    scene = flat_floor() if model.model.uses_scene else None
    # The stride stays 1: a first window that pays for lazy set-up (torch alone in this process)
    # must not raise it, or the late frame would wait for a second one.
    worker = ModelWorker(max_backlog=40, threads=1, policy=StridePolicy(max_stride=1))
    out: list[PublishedFrame] = []
    threads_seen: list[int] = []

    def deliver(frames: list[PublishedFrame]) -> None:  # runs on the worker thread
        threads_seen.append(torch.get_num_threads())
        out.extend(frames)

    job = worker.add(
        ModelJob(
            make_sampler=lambda: SessionSampler(model.model, scene, seed=1, stride=1, steps=1),
            deliver=deliver,
            on_error=lambda reason: None,
        )
    )
    frames = [_frame(k) for k in range(6)]
    for f in frames:  # all waiting before the worker starts
        worker.submit(job, f, None)
    worker.start()
    _wait_for(out, 6)
    late = _frame(6)
    worker.submit(job, late, None)  # now one frame at a time: a window each
    _wait_for(out, 7)
    worker.stop()
    assert threads_seen == [1, 1]  # set by the worker thread for itself at its start
    assert [f.seq for f in out] == list(range(7))
    assert job.stats.windows == 2 and job.stats.dropped_backlog == 0
    assert [f.t_capture_ns for f in out] == [f.t_capture_ns for f in [*frames, late]]
    for f in out:
        assert f.t_assembled_ns <= f.t_model_start_ns <= f.t_model_end_ns
    assert len({f.t_model_start_ns for f in out[:6]}) == 1  # one window took the backlog
    assert out[6].t_model_start_ns >= late.t_assembled_ns


def test_worker_refuses_a_bad_thread_count() -> None:
    with pytest.raises(ValueError, match="threads"):
        ModelWorker(threads=0)
