"""The Ray Serve backend on a local Ray (two CPUs): it publishes what the in-process backend does
for the demo replay with sampling that is not deterministic; the window whose replica is killed
while it computes is retried, served by the replacement Serve starts, and flagged
`model_restart`, and the session goes on; a
real gateway answers `/healthz` while its deployment holds a window, and reports a deployment that
is gone (`/readyz` 503, the session degraded) until it is back."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import signal
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES, Role
from model.sampler import PoseFrame, StreamingSampler
from replay.reader import read_recording
from service.backend import InProcessBackend, ModelBackend
from service.models import untrained_model
from service.scenes import flat_floor
from service.wire import FrameFlag, PublishedFrame
from service.worker import ModelJob, ModelWorker
from tests.service.service_server import Server, start_server, wait_for

ray = pytest.importorskip("ray", reason="Ray is not installed: pip install 's2stream[ray]'")
serve = pytest.importorskip("ray.serve")

from service.backend.ray_replica import WindowReplica  # noqa: E402
from service.backend.ray_serve import DEPLOYMENT, RayBackend, RayOptions  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "assets" / "demo.mcap"
MODEL = untrained_model("tiny", seed=0).model
SCENE = flat_floor()
NAMESPACE = "s2stream-tests"
GATE = "s2stream-test-gate"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A local Ray for this module; its GCS address for gateways in other processes."""
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, namespace=NAMESPACE)
    except Exception as exc:  # the only reason to skip: no Ray here
        pytest.skip(f"a local Ray cannot start here: {exc!r}")
    try:
        yield str(ray.get_runtime_context().gcs_address)
    finally:
        serve.shutdown()
        ray.shutdown()


def demo_frames(n: int) -> list[AssembledFrame]:
    """The demo recording as frames: at each head sample, every tracker's newest pose."""
    latest: dict[Role, Any] = {}
    frames: list[AssembledFrame] = []
    for s in read_recording(DEMO).samples:
        latest[s.role] = s
        if s.role is Role.HEAD and len(latest) == len(TRACKED_ROLES):
            pos = np.array([latest[r].position for r in TRACKED_ROLES], np.float64)
            quat = np.array([latest[r].orientation for r in TRACKED_ROLES], np.float64)
            k, t = len(frames), s.t_host_ns
            flags = np.zeros(3, np.uint8)
            frames.append(AssembledFrame(k, t, t, t, TRACKED_ROLES, pos, quat, flags))
            if len(frames) == n:
                break
    return frames


def stream(backend: ModelBackend, frames: list[AssembledFrame]) -> list[PoseFrame]:
    """Stride-1 windows with noise in every step (prior τ 1, noised start, K 2)."""
    sampler = StreamingSampler(MODEL, SCENE, seed=3, stride=1, steps=2)
    assert sampler.scene_hash is not None
    backend.add_scene(sampler.scene_hash, SCENE.points)
    out: list[PoseFrame] = []
    for f in frames:
        sampler.add(f.positions, f.orientations, f.t_capture_ns)
        request = sampler.prepare(cut_crop=not backend.cuts_scene)
        assert request is not None
        out += sampler.commit(request, backend.run(MODEL, [request])[0])
    return out


def test_the_ray_backend_publishes_what_the_in_process_one_does(cluster: str) -> None:
    assert MODEL.sampling.temperature == 1.0 and MODEL.sampling.noise_init
    assert MODEL.uses_scene  # the replica cuts and encodes the crops itself
    frames = demo_frames(40)
    backend = RayBackend(RayOptions(app="s2-equal"), runtime="torch", threads=1)
    backend.warm_up(MODEL)
    try:
        there = stream(backend, frames)
    finally:
        backend.close()
        serve.delete("s2-equal")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the replica: the same float rounding
    try:
        here = stream(InProcessBackend(), frames)
    finally:
        torch.set_num_threads(threads)
    assert len(here) == len(there) == len(frames)
    for a, b in zip(here, there, strict=True):
        np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=1e-5)
        np.testing.assert_allclose(a.local_rot, b.local_rot, rtol=0, atol=1e-5)
    assert sum(backend.stats.replica_windows.values()) == len(frames)
    assert (backend.compute_s() or 0.0) > 0  # measured in the replica


# --- a real gateway against a deployment the test holds ------------------------------------------


@ray.remote(num_cpus=0)
class Gate:
    """Holds every window that arrives while armed, until released (and counts them)."""

    def __init__(self) -> None:
        self.armed = False
        self.held = 0
        self.open = asyncio.Event()

    async def enter(self) -> None:
        if self.armed:
            self.held += 1
            await self.open.wait()

    def arm(self) -> None:
        self.armed, self.open = True, asyncio.Event()

    def release(self) -> None:
        self.armed = False
        self.open.set()

    def count(self) -> int:
        return self.held


class HeldReplica(WindowReplica):
    """The real replica behind a gate the test opens and closes."""

    async def __call__(self, call: Any) -> Any:
        await ray.get_actor(GATE, namespace=NAMESPACE).enter.remote()
        return await super().__call__(call)


def deploy_held(app: str) -> None:
    # Replicas cannot import this test module: its classes travel by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    d = serve.deployment(HeldReplica, name=DEPLOYMENT).options(
        num_replicas=1, ray_actor_options={"num_cpus": 0.5}
    )
    serve.run(d.bind(runtime="torch", threads=1), name=app, route_prefix=None)


def test_a_killed_replica_is_replaced_and_the_next_window_is_served_and_flagged(
    cluster: str,
) -> None:
    gate = Gate.options(name=GATE, namespace=NAMESPACE).remote()
    deploy_held("s2-kill")  # the backend finds it running and uses it
    backend = RayBackend(RayOptions(app="s2-kill", retry_s=120), runtime="torch", threads=1)
    worker = ModelWorker(backend, max_batch=1)
    got: list[PublishedFrame] = []
    errors: list[str] = []
    arrived = threading.Condition()

    def deliver(frames: list[PublishedFrame]) -> None:
        with arrived:
            got.extend(frames)
            arrived.notify_all()

    job = ModelJob(
        make_sampler=lambda: StreamingSampler(MODEL, SCENE, seed=1, stride=1, steps=1),
        deliver=deliver,
        on_error=errors.append,
        budget_ms=600_000,  # the stride stays 1 however slow the machine (one window a frame)
    )
    worker.warm_up(job.make_sampler, windows=1)
    worker.add(job)
    worker.start()

    def feed(frame: AssembledFrame) -> None:  # one window at a time: nothing piles up
        n, now = len(got), time.monotonic_ns()  # captured now: the latency stays in budget
        frame = dataclasses.replace(frame, t_grid_ns=now, t_capture_ns=now, t_assembled_ns=now)
        worker.submit(job, frame, None)
        with arrived:
            assert arrived.wait_for(lambda: len(got) > n or errors, timeout=180), "no frame"

    try:
        frames = demo_frames(12)
        for f in frames[:6]:
            feed(f)
        assert not any(f.flags & FrameFlag.MODEL_RESTART for f in got)
        ray.get(gate.arm.remote())
        n = len(got)
        now = time.monotonic_ns()
        worker.submit(job, dataclasses.replace(frames[6], t_capture_ns=now), None)
        wait_for(lambda: ray.get(gate.count.remote()) >= 1, "window 6 held in the replica", 120)
        os.kill(backend.ping()["pid"], signal.SIGKILL)  # the only replica, mid-window
        ray.get(gate.release.remote())
        with arrived:
            assert arrived.wait_for(lambda: len(got) > n or errors, timeout=180), "no frame"
        for f in frames[7:]:
            feed(f)
    finally:
        worker.stop()
        ray.get(gate.release.remote())
        serve.delete("s2-kill")
        ray.kill(gate)
    assert not errors and job.failed is None  # the session went on
    assert [f.seq for f in got] == list(range(len(frames)))
    flagged = [f.seq for f in got if f.flags & FrameFlag.MODEL_RESTART]
    assert flagged == [6]  # the window that lost its replica was retried, and only it
    assert backend.stats.retries >= 1
    assert len(backend.stats.replica_windows) == 2  # the killed replica and its replacement


def _status(server: Server, path: str) -> tuple[int, dict[str, Any]]:
    try:
        with urllib.request.urlopen(server.base + path, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_the_gateway_answers_while_its_deployment_holds_a_window_and_reports_it_gone(
    cluster: str, tmp_path: Path
) -> None:
    gate = Gate.options(name=GATE, namespace=NAMESPACE).remote()
    app = "s2-held"
    deploy_held(app)
    env = {
        "S2STREAM_MODEL_BACKEND": "ray",
        "S2STREAM_RAY_ADDRESS": cluster,
        "S2STREAM_RAY_APP": app,
        "S2STREAM_RAY_RETRY_S": "3",
        "S2STREAM_MODEL_RUNTIME": "torch",
        "S2STREAM_UNTRAINED_CONFIG": "tiny",
    }
    server = start_server(tmp_path, "--untrained", env=env)
    try:
        rest = server.rest()
        assert _status(server, "/readyz")[0] == 200
        ray.get(gate.arm.remote())
        sid = rest.create_session({"source": f"replay+hid:{DEMO}?loop=1"})["id"]
        wait_for(lambda: ray.get(gate.count.remote()) >= 1, "a window held in the replica", 120)
        # The window is still held: the gateway's loop answers all the same.
        assert _status(server, "/healthz") == (200, {"status": "ok"})
        assert rest.session(sid)["frames"]["published"] == 0
        assert ray.get(gate.count.remote()) >= 1
        ray.get(gate.release.remote())
        wait_for(lambda: rest.session(sid)["frames"]["published"] > 10, "frames after release")

        serve.delete(app)  # the deployment is gone
        _, body = wait_for(
            lambda: (r := _status(server, "/readyz"))[0] == 503 and r, "readyz 503", 60
        )
        assert any("model backend (ray)" in why for why in body["reasons"]), body
        s = wait_for(lambda: (d := rest.session(sid))["state"] == "degraded" and d, "degraded", 60)
        assert s["reason"].startswith("model backend:"), s["reason"]
        published = s["frames"]["published"]

        deploy_held(app)  # back
        wait_for(lambda: _status(server, "/readyz")[0] == 200, "readyz 200 again", 120)
        back = wait_for(
            lambda: (
                (d := rest.session(sid))["state"] == "live"
                and d["frames"]["published"] > published + 10
                and d
            ),
            "live again",
            120,
        )
        assert back["frames"]["dropped_model"] > 0
    finally:
        server.stop()
        ray.get(gate.release.remote())
        serve.delete(app)
        ray.kill(gate)
