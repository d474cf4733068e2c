"""The scheduler under load: a session's stride rises while the model is too slow for its
latency budget and falls back once it is fast again, frames say which stride made them, no
session starves, and admission refuses what the model cannot hold. The slow model is the real
in-process backend behind a delay (the `ModelBackend` seam), not a stand-in for the model.

Waits are bounded (they end as soon as the behaviour shows); nothing asserts a duration."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from service_server import Server

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES
from model.sampler import StreamingSampler, WindowModel, WindowRequest, WindowResult
from service.backend import InProcessBackend
from service.client import ServiceError
from service.models import untrained_model
from service.scenes import flat_floor
from service.wire import FrameFlag, PublishedFrame
from service.worker import ModelJob, ModelWorker, StridePolicy

MODEL = untrained_model("tiny", seed=0).model
SCENE = flat_floor() if MODEL.uses_scene else None


class DelayedBackend(InProcessBackend):
    """The in-process backend, each call first computing for `delay_s` of this thread's CPU
    time (a model that is too slow: the worker measures a window's cost in CPU time)."""

    def __init__(self, delay_s: float = 0.0) -> None:
        super().__init__()
        self.delay_s = delay_s

    def run(self, model: WindowModel, requests: Sequence[WindowRequest]) -> list[WindowResult]:
        until = time.thread_time() + self.delay_s
        while time.thread_time() < until:
            sum(range(1000))
        return super().run(model, requests)


def _frame(k: int) -> AssembledFrame:
    pos = np.array([[0.0, 1.6, 0.0], [0.25, 1.0, 0.15], [-0.25, 1.0, 0.15]])
    pos[:, 2] += k / 30.0
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    now = time.monotonic_ns()
    return AssembledFrame(k, now, now, now, TRACKED_ROLES, pos, quat, np.zeros(3, np.uint8))


def _until(cond: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class Feeder:
    """Submits one assembled frame per session every 1/30 s from its own thread."""

    def __init__(self, worker: ModelWorker, jobs: list[ModelJob]) -> None:
        self.worker, self.jobs = worker, jobs
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Feeder:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        k = 0
        while not self._stop.wait(1 / 30):
            for job in self.jobs:
                self.worker.submit(job, _frame(k), None)
            k += 1


def _job(worker: ModelWorker, out: list[PublishedFrame], seed: int = 1) -> ModelJob:
    return worker.add(
        ModelJob(
            make_sampler=lambda: StreamingSampler(
                MODEL, SCENE, seed=seed, stride=1, steps=1, guidance=False
            ),
            deliver=out.extend,
            on_error=lambda reason: None,
        )
    )


def test_the_stride_rises_under_a_slow_model_and_falls_back_when_it_is_fast() -> None:
    backend = DelayedBackend(delay_s=1.0)  # far over the budget: a backlog builds at stride 1
    policy = StridePolicy(budget_ms=600.0, max_stride=3, calm_s=0.3, hold_s=0.05)
    worker = ModelWorker(backend, policy=policy, threads=1)
    out: list[PublishedFrame] = []
    job = _job(worker, out)
    worker.start()
    try:
        with Feeder(worker, [job]):
            assert _until(lambda: job.stride == 3), f"stride stayed {job.stride}"
            raised = len(out)
            assert _until(lambda: len(out) > raised + 6)  # windows at the raised stride
            backend.delay_s = 0.0
            assert _until(lambda: job.stride == 1), f"stride stayed {job.stride}"
            back = len(out)
            assert _until(lambda: len(out) > back + 10)
    finally:
        worker.stop()
    assert job.stats.stride_raises >= 2 and job.stats.stride_falls >= 2
    assert [f.seq for f in out] == list(range(len(out)))  # contiguous: no frame lost or doubled
    strides = [f.stride for f in out]
    assert max(strides[raised : raised + 6]) >= 3
    for f in out:  # the flag marks exactly the frames of windows above the requested stride
        assert bool(f.flags & FrameFlag.ADAPTIVE_STRIDE) == (f.stride > 1)
    assert all(s == 1 for s in strides[-5:])  # fast again: one frame per window


def test_no_session_starves_and_each_keeps_its_own_stride_policy() -> None:
    backend = DelayedBackend(delay_s=0.05)
    policy = StridePolicy(budget_ms=150.0, max_stride=4, calm_s=0.3, hold_s=0.05)
    worker = ModelWorker(backend, policy=policy, max_batch=1, threads=1)  # a session per call
    outs: list[list[PublishedFrame]] = [[], [], []]
    jobs = [_job(worker, outs[i], seed=i) for i in range(3)]
    worker.start()
    try:
        with Feeder(worker, jobs):
            assert _until(lambda: all(len(o) >= 60 for o in outs)), [len(o) for o in outs]
    finally:
        worker.stop()
    for o in outs:  # every session is served, in order, without gaps
        assert [f.seq for f in o] == list(range(len(o)))
    assert all(j.stride > 1 for j in jobs)  # 3 × 30 windows/s of 50 ms cannot run at stride 1


def test_admission_refuses_what_the_model_cannot_hold() -> None:
    policy = StridePolicy(max_stride=1, budget_ms=5000.0)
    worker = ModelWorker(DelayedBackend(delay_s=0.05), policy=policy)
    assert worker.admission() is None  # nothing measured yet: accepted
    worker.warm_up(lambda: StreamingSampler(MODEL, SCENE, stride=1, steps=1), windows=2)
    assert worker.window_ms >= 50.0
    reason = worker.admission()  # 30 windows/s of ≥ 50 ms on one worker at stride 1
    assert reason is not None and "max_adaptive_stride" in reason
    reason = worker.admission(budget_ms=10.0)
    assert reason is not None and "latency_budget_ms" in reason
    policy = StridePolicy(max_stride=30, budget_ms=5000.0)
    generous = ModelWorker(DelayedBackend(delay_s=0.05), policy=policy)
    generous.warm_up(lambda: StreamingSampler(MODEL, SCENE, stride=1, steps=1), windows=2)
    assert generous.admission() is None  # one window/s of ≥ 50 ms fits


def test_a_slow_warm_up_does_not_refuse_every_session(monkeypatch: pytest.MonkeyPatch) -> None:
    """The warm-up ran while the machine was busy: a refusal resting on that measure alone is
    checked against a fresh one, while a model that really is too slow stays refused."""
    monkeypatch.setattr("service.worker.REMEASURE_NS", 0)
    backend = DelayedBackend(delay_s=0.05)
    worker = ModelWorker(backend, policy=StridePolicy(max_stride=1, budget_ms=5000.0))
    worker.warm_up(lambda: StreamingSampler(MODEL, SCENE, stride=1, steps=1), windows=2)
    assert worker.admit() is not None  # still slow when measured again
    backend.delay_s = 0.0  # the machine has calmed down
    assert worker.admission() is not None  # the warm-up's measure alone refuses
    assert worker.admit() is None and worker.window_ms < 50.0


def test_a_bad_policy_is_refused() -> None:
    with pytest.raises(ValueError, match="max_adaptive_stride"):
        ModelWorker(policy=StridePolicy(max_stride=0))
    with pytest.raises(ValueError, match="workers"):
        ModelWorker(workers=0)


def test_a_refused_session_gets_503_with_the_reason(server: Server) -> None:
    rest = server.rest()
    with pytest.raises(ServiceError) as refused:  # no window of the model fits in 1 ms
        rest.create_session({"source": "ingest:", "sampler": {"latency_budget_ms": 1}})
    assert refused.value.status == 503 and "latency_budget_ms" in refused.value.reason
    ok = rest.create_session({"source": "ingest:"})  # the default budget admits it
    assert ok["sampler"]["latency_budget_ms"] == 100.0 and ok["sampler"]["stride_effective"] == 1
    rest.delete_session(ok["id"])
