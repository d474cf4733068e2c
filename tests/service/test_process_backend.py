"""The process backend runs the same windows as the in-process one, in a model process of its
own: the same poses for the same requests (same seeds), the CPU time it reports, and a model
process that is killed is replaced for the next window while the lost call fails alone."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES
from model.sampler import PoseFrame, StreamingSampler
from service.backend import InProcessBackend, ModelBackend, ProcessBackend
from service.models import untrained_model
from service.scenes import flat_floor

MODEL = untrained_model("tiny", seed=0).model
SCENE = flat_floor() if MODEL.uses_scene else None


def _frame(k: int) -> AssembledFrame:
    pos = np.array([[0.0, 1.6, 0.0], [0.25, 1.0, 0.15], [-0.25, 1.0, 0.15]])
    pos[:, 2] += k / 30.0
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    return AssembledFrame(k, k, k, k, TRACKED_ROLES, pos, quat, np.zeros(3, np.uint8))


def _stream(backend: ModelBackend, frames: int, seed: int = 3) -> list[PoseFrame]:
    """Stride-1 windows with noise in every step (prior τ 1, noised start, K 2)."""
    sampler = StreamingSampler(MODEL, SCENE, seed=seed, stride=1, steps=2)
    out: list[PoseFrame] = []
    for k in range(frames):
        f = _frame(k)
        sampler.add(f.positions, f.orientations, f.t_capture_ns)
        request = sampler.prepare()
        assert request is not None
        out += sampler.commit(request, backend.run(MODEL, [request])[0])
    return out


@pytest.fixture(scope="module")
def process_backend() -> Iterator[ProcessBackend]:
    backend = ProcessBackend(workers=1)
    backend.warm_up(MODEL)
    yield backend
    backend.close()


def test_the_process_backend_publishes_what_the_in_process_one_does(
    process_backend: ProcessBackend,
) -> None:
    assert MODEL.sampling.temperature == 1.0 and MODEL.sampling.noise_init
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the model process: the same float rounding
    try:
        here = _stream(InProcessBackend(), 30)
    finally:
        torch.set_num_threads(threads)
    there = _stream(process_backend, 30)
    for a, b in zip(here, there, strict=True):
        np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=1e-5)
        np.testing.assert_allclose(a.local_rot, b.local_rot, rtol=0, atol=1e-5)
    cpu_s = process_backend.compute_s()
    assert cpu_s is not None and cpu_s > 0  # measured in the model process
    assert process_backend.pids and os.getpid() not in process_backend.pids


def test_a_killed_model_process_fails_one_call_and_the_next_is_served(
    process_backend: ProcessBackend,
) -> None:
    sampler = StreamingSampler(MODEL, SCENE, seed=1, stride=1, steps=1)
    for k in range(4):
        sampler.add(_frame(k).positions, _frame(k).orientations)
    request = sampler.prepare()
    assert request is not None
    (pid,) = process_backend.pids
    os.kill(pid, signal.SIGKILL)
    restarted = False
    try:
        result = process_backend.run(MODEL, [request])[0]
    except RuntimeError as exc:  # the call that met the dead process
        assert "model process" in str(exc)
        result = process_backend.run(MODEL, [request])[0]
        restarted = True
    assert process_backend.restarts == 1 or restarted
    frames = sampler.commit(request, result)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert process_backend.pids and pid not in process_backend.pids


def test_a_bad_worker_count_is_refused() -> None:
    with pytest.raises(ValueError, match="workers"):
        ProcessBackend(workers=0)


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="no /proc/self/fd on this OS")
def test_handing_models_to_a_model_process_leaks_no_file_descriptors() -> None:
    _stream(InProcessBackend(), 1)  # whatever the first use opens for good
    before = _open_fds()
    for seed in range(3):  # three services' worth of models, each with its own process
        backend = ProcessBackend(workers=1, runtime="torch", threads=1)
        model = untrained_model("tiny", seed=seed).model
        sampler = StreamingSampler(model, SCENE, seed=0, stride=1)
        f = _frame(0)
        sampler.add(f.positions, f.orientations)
        request = sampler.prepare()
        assert request is not None
        backend.run(model, [request])
        backend.close()
    assert _open_fds() - before < 10  # one per tensor was hundreds per model
