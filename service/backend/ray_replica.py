"""The model as a Ray Serve replica: what one replica of the window-model deployment runs.

A replica is stateless per call: a `Call` names its model and scenes by hash, with Ray object
references to fetch them once (then kept here, least recently used dropped), and carries window
requests whose scene crops are recipes (`model.scene_crop`): the replica cuts each crop from the
scene, encodes it (the cut points and encoded features cached by the crop's content key) and runs
`sample_batch` + `publish_window` through `InProcessBackend`, as every backend does. Calls from
several gateway threads (and gateways) are merged into one model batch per batch key
(`serve.batch`). The compute runs in a thread, so the replica's event loop keeps answering
`ping` while a batch computes.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import ray
import torch
from ray import serve

from model.sampler import WindowModel, WindowRequest, materialize_crop, materialize_cut
from service.backend.inprocess import InProcessBackend
from service.backend.packing import load_model, pack, unpack
from service.heap import freeze_long_lived

MODELS_KEPT = 4
SCENES_KEPT = 8
CROPS_KEPT = 1024


@dataclass(frozen=True)
class Call:
    """One gateway call: requests (packed) of one batch key, for the model with sha256 `model`.
    Object references sit inside lists so that Serve passes them through unresolved: the replica
    fetches only what it does not hold yet."""

    model: str
    model_ref: list[Any]
    scenes: dict[str, list[Any]]  # content hash → [ref to the scene's points (P, 3)]
    requests: Any


@dataclass(frozen=True)
class Reply:
    results: Any  # packed WindowResults, in request order
    cpu_s: float  # this call's share of the batch's compute thread CPU time
    replica: str  # the replica's actor id


class _Lru(OrderedDict[str, Any]):
    def __init__(self, capacity: int) -> None:
        super().__init__()
        self.capacity = capacity

    def take(self, key: str) -> Any | None:
        hit = self.get(key)
        if hit is not None:
            self.move_to_end(key)
        return hit

    def keep(self, key: str, value: Any) -> Any:
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.capacity:
            self.popitem(last=False)
        return value


class WindowReplica:
    """The deployment's class (`serve.deployment(WindowReplica)` in `service.backend.ray_serve`)."""

    def __init__(
        self,
        runtime: str = "torch",
        threads: int = 1,
        cache_dir: str | None = None,
        batch_calls: int = 4,
        batch_wait_s: float = 0.002,
    ) -> None:
        torch.set_num_threads(threads)
        self.threads = threads
        cache = None if cache_dir is None else Path(cache_dir)
        self.backend = InProcessBackend(runtime=runtime, threads=threads, cache_dir=cache)
        self.models = _Lru(MODELS_KEPT)
        self.scenes = _Lru(SCENES_KEPT)
        self.crops = _Lru(CROPS_KEPT)
        self.id = ray.get_runtime_context().get_actor_id() or f"pid-{os.getpid()}"
        self._lock = threading.Lock()  # one batch computes at a time (torch threads are set)
        batched: Any = self._batched  # serve.batch's wrapper carries its settings
        batched.set_max_batch_size(batch_calls)
        batched.set_batch_wait_timeout_s(batch_wait_s)

    async def __call__(self, call: Call) -> Reply:
        reply: Reply = await self._batched(call)
        return reply

    async def ping(self) -> dict[str, Any]:
        return {"replica": self.id, "pid": os.getpid()}

    @serve.batch(max_batch_size=4, batch_wait_timeout_s=0.002)
    async def _batched(self, calls: list[Call]) -> list[Reply]:
        return await asyncio.to_thread(self._run_calls, calls)

    def _run_calls(self, calls: list[Call]) -> list[Reply]:
        """Each call's results; calls of one model and batch key go through one forward pass."""
        with self._lock:
            torch.set_num_threads(self.threads)  # this thread may be new to torch
            t0 = time.thread_time()
            prepared = [self._requests(c) for c in calls]
            groups: dict[tuple[Any, ...], list[int]] = {}
            for i, (model, reqs) in enumerate(prepared):
                if reqs:
                    groups.setdefault((id(model), reqs[0].key), []).append(i)
            results: list[list[Any]] = [[] for _ in calls]
            for members in groups.values():
                model = prepared[members[0]][0]
                merged = [r for i in members for r in prepared[i][1]]
                out = iter(self.backend.run(model, merged))
                for i in members:
                    results[i] = [next(out) for _ in prepared[i][1]]
            cpu = time.thread_time() - t0
        total = max(1, sum(len(r) for _, r in prepared))
        return [
            Reply(pack(res), cpu * len(reqs) / total, self.id)
            for res, (_, reqs) in zip(results, prepared, strict=True)
        ]

    def _requests(self, call: Call) -> tuple[WindowModel, list[WindowRequest]]:
        """The call's model (fetched once) and its requests, made local: the batch key names this
        copy of the model, and every scene crop is cut here."""
        model = self.models.take(call.model)
        if model is None:
            model = self.models.keep(call.model, load_model(ray.get(call.model_ref[0])))
            freeze_long_lived()
        requests = []
        for r in unpack(call.requests):
            r = dataclasses.replace(r, key=r.key._replace(model=id(model)))
            if r.crop_spec is not None and r.crop is None:
                r = self._cut(r, call, model)
            requests.append(r)
        return model, requests

    def _cut(self, request: WindowRequest, call: Call, model: WindowModel) -> WindowRequest:
        spec = request.crop_spec
        assert spec is not None
        world = self.crops.take(spec.key)
        if world is not None:
            return materialize_cut(request, world)
        points = self.scenes.take(spec.scene)
        if points is None:
            ref = call.scenes.get(spec.scene)
            if ref is None:
                raise ValueError(f"scene {spec.scene[:12]}… was not sent with the call")
            points = self.scenes.keep(spec.scene, np.asarray(ray.get(ref[0]), np.float32))
        request, world = materialize_crop(request, points, model.cfg.scene)
        self.crops.keep(spec.key, world)
        return request
