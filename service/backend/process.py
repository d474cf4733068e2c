"""The process backend: the window model runs in model processes beside the service's own.

The service's event loop (drivers, assembly, sockets) and its model worker threads share one
interpreter lock; under many sessions the loop holds it most of the time and the model cannot
use the second core. Here each model worker thread owns one child process (spawned, so nothing
of the parent's threads is inherited) that holds a copy of each model it was sent and runs
`sample_batch` + `publish_window` on the requests it receives over a pipe, in the chosen
runtime, with its own scene-feature cache. Requests and results are plain tensors and arrays,
pickled; the parent blocks in the pipe without the lock while the child computes.

A child that dies is started again for the next call; the call that lost it raises, so the
scheduler fails only the sessions of that window (docs/service.md, Model worker).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing as mp
import queue
import threading
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.sampler import WindowModel, WindowRequest, WindowResult
from service.backend.packing import load_model, model_bytes, pack, unpack
from service.heap import freeze_long_lived

log = logging.getLogger(__name__)


class _Child:
    """One model process and the models it already holds (by the parent's model id)."""

    def __init__(self, runtime: str, threads: int, cache_dir: Path | None) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child_end = ctx.Pipe()
        self.proc = ctx.Process(
            target=_serve,
            args=(child_end, runtime, threads, cache_dir),
            name="s2stream-model",
            daemon=True,
        )
        self.proc.start()
        child_end.close()
        self.models: set[int] = set()

    def call(
        self, model: WindowModel, requests: Sequence[WindowRequest]
    ) -> tuple[list[WindowResult], float]:
        """The results and the CPU seconds the child spent on them."""
        key = id(model)
        if key not in self.models:
            self.conn.send(("model", key, model_bytes(model)))
            self._reply()
            self.models.add(key)
        self.conn.send(("run", key, pack(list(requests))))
        results, cpu_s = self._reply()
        return unpack(results), float(cpu_s)

    def _reply(self) -> Any:
        status, value = self.conn.recv()
        if status == "error":
            raise RuntimeError(f"model process: {value}")
        return value

    def close(self) -> None:
        with contextlib.suppress(OSError):  # already gone
            self.conn.send(("stop", 0, None))
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
        self.conn.close()


class ProcessBackend:
    """Up to `workers` model processes, started on first use; a call takes a free one."""

    name = "process"
    cuts_scene = False

    def __init__(
        self,
        *,
        workers: int = 1,
        runtime: str = "torch",
        threads: int = 1,
        cache_dir: Path | None = None,
    ) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers, self.runtime, self.threads, self.cache_dir = (
            workers, runtime, threads, cache_dir
        )  # fmt: skip
        self._free: queue.SimpleQueue[_Child] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._local = threading.local()
        self._children: list[_Child] = []
        self.restarts = 0

    def _take(self) -> _Child:
        with self._lock:
            if self._free.empty() and len(self._children) < self.workers:
                child = _Child(self.runtime, self.threads, self.cache_dir)
                self._children.append(child)
                return child
        child = self._free.get()  # every process busy: wait for one
        if child.proc.is_alive():
            return child
        with self._lock:  # it died: start another in its place
            self._children.remove(child)
            self.restarts += 1
            log.warning("model process %s ended (exit %s): starting another",
                        child.proc.pid, child.proc.exitcode)  # fmt: skip
            child = _Child(self.runtime, self.threads, self.cache_dir)
            self._children.append(child)
        return child

    def run(self, model: WindowModel, requests: Sequence[WindowRequest]) -> list[WindowResult]:
        child = self._take()
        try:
            results, cpu_s = child.call(model, requests)
        except (EOFError, OSError) as exc:
            child.proc.kill()  # make sure it is gone, so that `_take` replaces it
            child.proc.join(timeout=5)
            raise RuntimeError(f"the model process ended during a window ({exc!r})") from None
        finally:
            self._free.put(child)
        self._local.cpu_s = cpu_s
        return results

    def compute_s(self) -> float | None:
        """The model process's CPU seconds for this thread's last call."""
        return getattr(self._local, "cpu_s", None)

    def add_scene(self, key: str, points: np.ndarray) -> None:
        pass  # requests carry their crops

    def retried(self) -> bool:
        return False  # a lost call fails; the next one starts another process

    def health(self) -> str | None:
        return None

    def warm_up(self, model: WindowModel) -> None:
        with self._lock:  # start every process now, each with the model and its runtime
            while len(self._children) < self.workers:
                child = _Child(self.runtime, self.threads, self.cache_dir)
                self._children.append(child)
                self._free.put(child)
            children = list(self._children)
        for child in children:
            child.call(model, [])

    def close(self) -> None:
        with self._lock:
            children, self._children = self._children, []
        for child in children:
            child.close()

    @property
    def pids(self) -> list[int]:
        return [c.proc.pid for c in self._children if c.proc.pid is not None]


def _serve(conn: Connection, runtime: str, threads: int, cache_dir: Path | None) -> None:
    """The child's loop: ("model", key, model) | ("run", key, requests) | ("stop", …)."""
    from service.backend.inprocess import InProcessBackend

    torch.set_num_threads(threads)
    backend = InProcessBackend(runtime=runtime, threads=threads, cache_dir=cache_dir)
    models: dict[int, WindowModel] = {}
    while True:
        try:
            op, key, payload = conn.recv()
        except (EOFError, OSError):
            return  # the service went away
        if op == "stop":
            return
        try:
            if op == "model":
                models[key] = load_model(payload)
                backend.warm_up(models[key])
                freeze_long_lived()
                conn.send(("ok", None))
                continue
            model = models[key]
            # The batch key names the parent's model object; here it is this copy.
            t0 = time.thread_time()
            own = [
                dataclasses.replace(r, key=r.key._replace(model=id(model))) for r in unpack(payload)
            ]
            results = pack(backend.run(model, own)) if own else []
            conn.send(("ok", (results, time.thread_time() - t0)))
        except Exception as exc:  # the window fails, the process stays
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
