"""The Ray Serve backend: the window model runs in the replicas of a Serve deployment, on this
machine or across a Ray cluster, while sessions and their window state stay in the service (the
gateway).

- **Connecting.** `ray_address` (else `RAY_ADDRESS`, else a local Ray started here). The Serve
  application `ray_app` is deployed by the first gateway that finds it missing; later gateways
  (and restarts) use the running one, so several gateways share its replicas.
- **Models and scenes by hash.** Each model goes to Ray's object store once (its `torch.save`
  bytes, named by their sha256); each scene's points likewise, by content hash (`add_scene`). A
  call names them by hash with the references beside, and a replica fetches only what it does
  not hold. Requests carry scene crops as recipes; replicas cut and encode them
  (`service.backend.ray_replica`). A request never carries a point cloud.
- **Faults.** A call that fails because of where it ran (its replica died mid-window, the
  cluster is unreachable) is retried, on whichever replica Serve routes it to, for up to
  `retry_s`; the frames of a retried window carry the `model_restart` flag (`retried`). A call
  made while no replica is up is queued by Serve, not failed: a probe thread pings the
  deployment every second, and a call gives up once the probe has had no answer for `retry_s`.
  Past that, `BackendUnavailable`: the session waits for the model instead of failing. An error
  inside the model (a bad request) is not retried. `health` (for `/readyz` and the sessions)
  reads the probe's verdict, never a remote call.
- Every remote call runs on the model worker threads or the probe thread, never on the event
  loop.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from model.sampler import WindowModel, WindowRequest, WindowResult
from service.backend.base import BackendUnavailable
from service.backend.packing import model_bytes, pack, unpack

log = logging.getLogger(__name__)

DEPLOYMENT = "window-model"
PROBE_S = 1.0  # between health pings
PING_TIMEOUT_S = 5.0
POLL_S = 0.5  # slices of the wait for a reply (the probe's verdict is read between them)
WINDOW_TIMEOUT_S = 300.0  # one window call, however busy the replicas
CONNECT_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class RayOptions:
    """The `ray_*` settings (docs/ops.md, "Scaling out with Ray Serve")."""

    address: str | None = None
    app: str = "s2stream"
    replicas: int = 1
    replica_cpus: float = 0.5
    replica_gpus: float = 0.0
    batch_calls: int = 1
    batch_wait_ms: float = 2.0
    retry_s: float = 10.0


@dataclass
class RayStats:
    """Counted on the gateway, read by `/metrics`."""

    retries: int = 0
    replica_windows: dict[str, int] = field(default_factory=dict)


def ray_available() -> str | None:
    """Why the Ray backend cannot be used here (None: it can)."""
    try:
        import ray  # noqa: F401
        from ray import serve  # noqa: F401
    except ImportError as exc:
        return f"Ray Serve is not installed ({exc}); pip install 's2stream[ray]'"
    return None


def deploy(options: RayOptions, *, runtime: str, threads: int, cache_dir: Path | None) -> Any:
    """Deploy (or update) the window-model application on the connected cluster: its handle."""
    from ray import serve

    from service.backend.ray_replica import WindowReplica

    serve.start(proxy_location="Disabled")  # no HTTP: gateways call the deployment by handle
    actor: dict[str, Any] = {"num_cpus": options.replica_cpus}
    if options.replica_gpus > 0:
        actor["num_gpus"] = options.replica_gpus
    app = (
        serve.deployment(WindowReplica, name=DEPLOYMENT)
        .options(
            num_replicas=options.replicas,
            ray_actor_options=actor,
            max_ongoing_requests=max(8, 2 * options.batch_calls),
        )
        .bind(
            runtime=runtime,
            threads=threads,
            cache_dir=None if cache_dir is None else str(cache_dir),
            batch_calls=options.batch_calls,
            batch_wait_s=options.batch_wait_ms / 1000.0,
        )
    )
    return serve.run(app, name=options.app, route_prefix=None)


class _ModelError(Exception):
    """An error raised by the model inside a replica."""


class RayBackend:
    name = "ray"
    cuts_scene = True

    def __init__(
        self,
        options: RayOptions | None = None,
        *,
        runtime: str = "torch",
        threads: int = 1,
        cache_dir: Path | None = None,
    ) -> None:
        missing = ray_available()
        if missing is not None:
            raise RuntimeError(missing)
        self.options = options or RayOptions()
        self.runtime, self.threads, self.cache_dir = runtime, threads, cache_dir
        self.stats = RayStats()
        self._handle: Any = None
        self._models: dict[int, tuple[str, list[Any]]] = {}  # id(model) → (sha256, [ref])
        self._scenes: dict[str, Any] = {}  # content hash → points, until put
        self._scene_refs: dict[str, list[Any]] = {}
        self._lock = threading.Lock()
        self._local = threading.local()
        self._health: str | None = "not connected to Ray yet"
        self._down_since: float | None = None  # since when no ping has been answered
        self._stop = threading.Event()
        self._probe: threading.Thread | None = None

    # --- lifecycle -----------------------------------------------------------------------------

    def warm_up(self, model: WindowModel) -> None:
        """Connect, find or deploy the application, send the model, start the health probe."""
        self._connect()
        self._model_ref(model)
        if self._probe is None:
            self._probe = threading.Thread(target=self._probe_loop, name="ray-probe", daemon=True)
            self._probe.start()

    def close(self) -> None:
        self._stop.set()
        if self._probe is not None:
            self._probe.join(timeout=PING_TIMEOUT_S + 1)

    def _connect(self) -> None:
        import ray
        from ray import serve

        with self._lock:
            if self._handle is not None:
                return
            if not ray.is_initialized():
                where = self.options.address or "RAY_ADDRESS or a local Ray"
                log.info("connecting to Ray (%s)", where)
                try:
                    ray.init(
                        address=self.options.address,
                        namespace="s2stream",
                        log_to_driver=False,
                        ignore_reinit_error=True,
                    )
                except Exception as exc:
                    raise RuntimeError(
                        f"cannot reach the Ray cluster ({where}): {exc}; start it "
                        f"(`ray start --head`) or set S2STREAM_RAY_ADDRESS"
                    ) from exc
            app = self.options.app
            running = serve.status().applications.get(app)  # empty while Serve is not started
            if running is not None and running.status in ("RUNNING", "DEPLOYING"):
                log.info("Ray Serve application %r is %s: using its replicas", app,
                         running.status.lower())  # fmt: skip
                self._handle = serve.get_app_handle(app)
            else:
                log.info("deploying Ray Serve application %r (%d replica(s), %g CPU, %g GPU each)",
                         app, self.options.replicas, self.options.replica_cpus,
                         self.options.replica_gpus)  # fmt: skip
                self._handle = deploy(
                    self.options, runtime=self.runtime, threads=self.threads,
                    cache_dir=self.cache_dir,
                )  # fmt: skip
            self._health = None

    # --- calls -----------------------------------------------------------------------------

    def add_scene(self, key: str, points: np.ndarray) -> None:
        with self._lock:
            if key not in self._scene_refs:
                self._scenes[key] = points

    def run(self, model: WindowModel, requests: Sequence[WindowRequest]) -> list[WindowResult]:
        from service.backend.ray_replica import Call

        self._local.retried = False
        if not requests:
            return []
        self._connect()
        sha, ref = self._model_ref(model)
        scenes = self._scene_refs_for(requests)
        # The recipe travels; points cut at the gateway (a sampler told to cut) stay here.
        sent = [replace(r, crop=None, points=None) if r.crop_spec else r for r in requests]
        call = Call(sha, ref, scenes, pack(sent))
        reply = self._call(call)
        with self._lock:
            n = self.stats.replica_windows.get(reply.replica, 0)
            self.stats.replica_windows[reply.replica] = n + len(requests)
        self._local.cpu_s = reply.cpu_s
        results: list[WindowResult] = unpack(reply.results)
        return results

    def _call(self, call: Any) -> Any:
        """The reply, retried on faults of where it ran until `retry_s` after the first fault."""
        give_up: float | None = None  # set at the first fault
        delay = 0.05
        while True:
            try:
                reply = self._await(self._handle.remote(call))
            except _ModelError as exc:  # the same on any replica: not retried
                raise RuntimeError(f"model replica: {exc}") from None
            except Exception as exc:  # the replica, the routing or the cluster
                now = time.monotonic()
                if give_up is None:
                    give_up = now + self.options.retry_s
                    log.warning("model window failed where it ran (%r): retrying", exc)
                if now + delay >= give_up or isinstance(exc, BackendUnavailable):
                    reason = f"no Ray Serve replica answered for {self.options.retry_s:g} s ({exc})"
                    self._health = reason
                    raise BackendUnavailable(reason) from None
                with self._lock:
                    self.stats.retries += 1
                self._local.retried = True
                time.sleep(delay)
                delay = min(1.0, 2 * delay)
                continue
            if give_up is not None:
                log.info("model window served after a retry (replica %s)", reply.replica)
            return reply

    def _await(self, response: Any) -> Any:
        """The response's reply. Serve queues a request while no replica is up rather than fail
        it, so the wait goes in slices: it ends when the probe has found no replica answering
        for `retry_s` (or after WINDOW_TIMEOUT_S), not when a window is merely slow."""
        from ray.exceptions import RayTaskError

        t0 = time.monotonic()
        while True:
            try:
                return response.result(timeout_s=POLL_S)
            except RayTaskError as exc:
                raise _ModelError(repr(exc.cause)) from None
            except TimeoutError:
                down = self._down_for()
                if down < self.options.retry_s and time.monotonic() - t0 < WINDOW_TIMEOUT_S:
                    continue
                response.cancel()
                why = f"none answers pings for {down:.0f} s" if down else "the window timed out"
                raise BackendUnavailable(why) from None

    def _down_for(self) -> float:
        since = self._down_since
        return 0.0 if since is None else time.monotonic() - since

    def _model_ref(self, model: WindowModel) -> tuple[str, list[Any]]:
        import ray

        with self._lock:
            known = self._models.get(id(model))
            if known is None:
                data = model_bytes(model)
                known = (hashlib.sha256(data).hexdigest(), [ray.put(data)])
                self._models[id(model)] = known
            return known

    def _scene_refs_for(self, requests: Sequence[WindowRequest]) -> dict[str, list[Any]]:
        import ray

        needed = {r.crop_spec.scene for r in requests if r.crop_spec is not None}
        out: dict[str, list[Any]] = {}
        with self._lock:
            for key in needed:
                if key not in self._scene_refs:
                    points = self._scenes.pop(key, None)
                    if points is None:
                        raise ValueError(f"scene {key[:12]}… was never added to the backend")
                    self._scene_refs[key] = [ray.put(points)]
                out[key] = self._scene_refs[key]
        return out

    # --- state ---------------------------------------------------------------------------------

    def retried(self) -> bool:
        return bool(getattr(self._local, "retried", False))

    def compute_s(self) -> float | None:
        """The replica's CPU seconds for this thread's last call (its share of the batch)."""
        return getattr(self._local, "cpu_s", None)

    def health(self) -> str | None:
        return self._health

    def ping(self) -> dict[str, Any]:
        """One replica's id and pid (a remote call: never from the event loop)."""
        self._connect()
        reply: dict[str, Any] = self._handle.ping.remote().result(timeout_s=PING_TIMEOUT_S)
        return reply

    def _probe_loop(self) -> None:
        while not self._stop.wait(PROBE_S):
            try:
                self.ping()
            except Exception as exc:
                if self._down_since is None:
                    self._down_since = time.monotonic()
                    log.warning("Ray Serve deployment not answering: %r", exc)
                self._health = f"no Ray Serve replica of {self.options.app!r} answers ({exc!r})"
            else:
                if self._health is not None:
                    log.info("Ray Serve deployment answers again")
                self._down_since = None
                self._health = None
