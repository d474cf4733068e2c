"""The in-process backend: the window model runs in the service's own model worker threads.

`runtime` picks how the networks run (`model.runtime`: torch eager, torch.compile, ONNX Runtime
or int8), built once per model on first use. Encoded scene crops are shared by every session in
one cache (a memo: a miss is encoded again, with the same result).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from model.sampler import (
    SceneFeatureCache,
    WindowModel,
    WindowRequest,
    WindowResult,
    publish_window,
    sample_batch,
)

log = logging.getLogger(__name__)


class InProcessBackend:
    name = "inprocess"
    cuts_scene = False

    def __init__(
        self,
        *,
        runtime: str = "torch",
        threads: int = 1,
        cache_dir: Path | None = None,
        scene_cache: int = 256,
    ) -> None:
        self.runtime = runtime
        self.threads = threads
        self.cache_dir = cache_dir
        self.scenes = SceneFeatureCache(capacity=scene_cache)
        self._nets: dict[int, object | None] = {}
        self._lock = threading.Lock()

    def run(self, model: WindowModel, requests: Sequence[WindowRequest]) -> list[WindowResult]:
        motions = sample_batch(model, requests, scene_cache=self.scenes, nets=self._nets_for(model))
        return [publish_window(model, r, m) for r, m in zip(requests, motions, strict=True)]

    def compute_s(self) -> float | None:
        return None  # computed on the calling thread

    def add_scene(self, key: str, points: np.ndarray) -> None:
        pass  # requests carry their crops

    def retried(self) -> bool:
        return False

    def health(self) -> str | None:
        return None

    def warm_up(self, model: WindowModel) -> None:
        self._nets_for(model)

    def close(self) -> None:
        with self._lock:
            self._nets.clear()

    def _nets_for(self, model: WindowModel) -> object | None:
        """The model's networks in the chosen runtime (None: the model's own torch modules)."""
        if self.runtime == "torch":
            return None
        with self._lock:  # built once per model, even when two workers ask at once
            key = id(model)
            if key not in self._nets:
                self._nets[key] = self._build(model)
            return self._nets[key]

    def _build(self, model: WindowModel) -> object | None:
        from model.runtime import make_nets
        from model.s2fusion import S2Fusion

        if not isinstance(model, S2Fusion):  # the regression baseline has no networks to swap
            log.info("model runtime %s: the baseline model runs on torch", self.runtime)
            return None
        nets = make_nets(model, self.runtime, threads=self.threads, cache_dir=self.cache_dir)
        log.info("model runtime %s ready", self.runtime)
        return nets
