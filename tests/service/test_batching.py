"""The worker's batched forward pass publishes, for each session, what its sampler publishes alone
(each window's noise comes from its own session's seed), and keeps sessions that cannot share a
pass apart."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable

import numpy as np

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES
from model.sampler import PoseFrame
from model.sampler import StreamingSampler as SessionSampler
from service.backend import InProcessBackend
from service.models import untrained_model
from service.scenes import flat_floor
from service.wire import PublishedFrame
from service.worker import ModelJob, ModelWorker

MODEL = untrained_model("tiny", seed=0).model
SCENE = flat_floor() if MODEL.uses_scene else None


def _frame(k: int) -> AssembledFrame:
    pos = np.array([[0.0, 1.6, 0.0], [0.25, 1.0, 0.15], [-0.25, 1.0, 0.15]])
    pos[:, 2] += k / 30.0  # walking forward at 1 m/s
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    return AssembledFrame(k, k, k + 1, k + 2, TRACKED_ROLES, pos, quat, np.zeros(3, np.uint8))


def _alone(seed: int, frames: list[AssembledFrame]) -> list[PoseFrame]:
    """The same window schedule as the worker's (every frame pending goes in one window)."""
    sampler = SessionSampler(MODEL, SCENE, seed=seed)
    for f in frames:
        sampler.add(f.positions, f.orientations, f.t_capture_ns)
    return sampler.flush()


def test_worker_batch_equals_each_session_alone_with_its_own_seed() -> None:
    worker = ModelWorker(max_batch=4)
    out: dict[int, list[PublishedFrame]] = {1: [], 2: []}
    done = threading.Event()

    def deliver(seed: int) -> Callable[[list[PublishedFrame]], None]:
        def put(frames: list[PublishedFrame]) -> None:
            out[seed].extend(frames)
            if all(out.values()):
                done.set()

        return put

    jobs = {
        seed: worker.add(
            ModelJob(
                make_sampler=lambda seed=seed: SessionSampler(MODEL, SCENE, seed=seed),
                deliver=deliver(seed),
                on_error=lambda reason: None,
            )
        )
        for seed in (1, 2)
    }
    frames = [_frame(k) for k in range(2 * jobs[1].stride)]
    for job in jobs.values():  # both due before the worker starts: one pass for the two
        for f in frames:
            worker.submit(job, f, None)
    worker.start()
    try:
        assert done.wait(timeout=60), "the worker published nothing"
    finally:
        worker.stop()
    assert (worker.batches, worker.windows) == (1, 2)
    assert all(j.stats.batched_windows == 1 for j in jobs.values())
    for seed in (1, 2):
        alone = _alone(seed, frames)
        assert [f.seq for f in out[seed]] == list(range(len(frames)))
        assert [f.t_capture_ns for f in out[seed]] == [f.t_capture_ns for f in frames]
        for got, want in zip(out[seed], alone, strict=True):  # float32 rounding of the batch
            np.testing.assert_allclose(got.joints, want.joints, rtol=0, atol=1e-4)
            np.testing.assert_allclose(got.local_rot, want.local_rot, rtol=0, atol=1e-4)
    assert not np.allclose(out[1][-1].joints, out[2][-1].joints, atol=1e-3)  # seeds differ


def test_a_backend_call_publishes_per_session_and_keys_tell_who_may_share() -> None:
    a = SessionSampler(MODEL, SCENE, seed=1)
    b = SessionSampler(MODEL, SCENE, seed=2)
    fewer_steps = SessionSampler(MODEL, SCENE, seed=1, steps=1)
    assert a.batch_key == b.batch_key != fewer_steps.batch_key
    # The stride and the crop's cell decide when and where a window is cut, not how it is
    # sampled: sessions that differ in them still share a forward pass.
    other = dataclasses.replace(MODEL.sampling, stride=4, cache_region=0.5, floor_anchor=False)
    assert SessionSampler(MODEL, SCENE, other, seed=3).batch_key == a.batch_key
    for k in range(3):
        f = _frame(k)
        a.add(f.positions, f.orientations, f.t_capture_ns)
    f = _frame(0)
    b.add(f.positions, f.orientations, f.t_capture_ns)
    ra, rb = a.prepare(), b.prepare()
    assert ra is not None and rb is not None
    results = InProcessBackend().run(MODEL, [ra, rb])
    published = [a.commit(ra, results[0]), b.commit(rb, results[1])]
    assert [[p.index for p in ps] for ps in published] == [[0, 1, 2], [0]]
    assert (a.pending, b.pending, a.runs, b.runs) == (0, 0, 1, 1)


def test_the_worker_and_the_sampler_alone_give_one_pose_per_window_seed() -> None:
    """Sampling that is not deterministic (prior τ 1, noised start, K 2): the service path
    (worker → in-process backend, beside another session) and the sampler's own `push` draw the
    same noise for the same window, from (session seed, window index) alone."""
    assert MODEL.sampling.temperature == 1.0 and MODEL.sampling.noise_init
    worker = ModelWorker(max_batch=4, threads=1)
    out: dict[int, list[PublishedFrame]] = {7: [], 8: []}
    jobs = {
        seed: worker.add(
            ModelJob(
                make_sampler=lambda seed=seed: SessionSampler(MODEL, SCENE, seed=seed, steps=2),
                deliver=out[seed].extend,
                on_error=lambda reason: None,
            )
        )
        for seed in (7, 8)
    }
    stride = jobs[7].stride
    frames = [_frame(k) for k in range(5 * stride)]
    worker.start()
    try:
        for w in range(5):  # one stride at a time: the windows of `push`
            for job in jobs.values():
                for f in frames[w * stride : (w + 1) * stride]:
                    worker.submit(job, f, None)
            deadline = threading.Event()
            for _ in range(6000):
                if all(len(o) == (w + 1) * stride for o in out.values()):
                    break
                deadline.wait(0.01)
    finally:
        worker.stop()
    alone = SessionSampler(MODEL, SCENE, seed=7, steps=2)
    pushed = [p for f in frames for p in alone.push(f.positions, f.orientations, f.t_capture_ns)]
    assert len(out[7]) == len(pushed) == len(frames)
    for got, want in zip(out[7], pushed, strict=True):  # float32 rounding of the batch only
        np.testing.assert_allclose(got.joints, want.joints, rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.local_rot, want.local_rot, rtol=0, atol=1e-4)
    other = [p.joints for p in out[8]]  # another seed: other noise, another body
    assert np.abs(np.stack(other) - np.stack([p.joints for p in pushed])).max() > 1e-2
