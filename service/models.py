"""Which model the service runs: a checkpoint file, the shipped `checkpoints/s2fusion.pt`, or,
for development only and only when asked (`--untrained`), a randomly initialised `realtime` model
with a fixed seed. An untrained model is never silent: every hello, status and frame says so.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.config import get_config
from model.s2fusion import S2Fusion
from model.sampler import WindowModel
from model.skeleton import NUM_JOINTS, PARENTS
from service.responses import ModelInfo

log = logging.getLogger(__name__)


@dataclass
class LoadedModel:
    model: WindowModel
    name: str  # the checkpoint path, or "untrained:<config>"
    sha256: str
    untrained: bool
    meta: dict[str, Any]

    @property
    def fps(self) -> float:
        return float(self.model.cfg.fps)

    def rest_positions(self) -> np.ndarray:
        """(22, 3) rest joint positions of the model's body (from its offsets)."""
        off = self.model.offsets.detach().cpu().double().numpy()
        rest = np.zeros((NUM_JOINTS, 3))
        for j in range(NUM_JOINTS):
            rest[j] = off[j] + (rest[PARENTS[j]] if PARENTS[j] >= 0 else 0.0)
        return rest

    def describe(self) -> ModelInfo:
        cfg = self.model.cfg
        return ModelInfo(
            name=Path(self.name).name,  # the file, not where it lies on the server
            sha256=self.sha256,
            untrained=self.untrained,
            config=cfg.name,
            window=cfg.window,
            stride=self.model.sampling.stride,
            steps=self.model.sampling.steps,
            uses_scene=self.model.uses_scene,
        )


SHIPPED_NAME = "s2fusion.pt"  # the model card's model; baseline.pt beside it is for the report


def shipped_checkpoint(directory: Path) -> Path | None:
    """`s2fusion.pt` in the checkpoints directory, if it is there."""
    path = directory / SHIPPED_NAME
    return path if path.is_file() else None


def untrained_model(config: str = "realtime", seed: int = 0) -> LoadedModel:
    cfg = get_config(config)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = S2Fusion(cfg.model, cfg.sampler).eval()
    digest = hashlib.sha256(f"untrained:{config}:{seed}".encode()).hexdigest()
    return LoadedModel(model, f"untrained:{config}", digest, True, {"seed": seed})


class ModelStore:
    """Loads each checkpoint once; sessions naming the same file share one model (and batch)."""

    def __init__(
        self, *, default: Path | None, untrained: bool, config: str = "realtime", seed: int = 0
    ) -> None:
        self._default_path = default
        self._untrained = untrained
        self._config, self._seed = config, seed
        self._cache: dict[str, LoadedModel] = {}
        self._lock = threading.Lock()

    def default(self) -> LoadedModel:
        if self._default_path is not None:
            return self.get(self._default_path)
        if not self._untrained:
            raise ValueError(
                "no model: no checkpoints/*.pt is shipped and none was given; pass --checkpoint "
                "PATH, or --untrained for development with random weights"
            )
        with self._lock:
            key = f"untrained:{self._config}"
            if key not in self._cache:
                log.warning("UNTRAINED MODEL: random %s weights (seed %d), development only",
                            self._config, self._seed)  # fmt: skip
                self._cache[key] = untrained_model(self._config, self._seed)
            return self._cache[key]

    def get(self, path: Path) -> LoadedModel:
        key = str(Path(path).resolve())
        with self._lock:
            hit = self._cache.get(key)
            if hit is None:
                model, meta = load_checkpoint(path)
                hit = LoadedModel(model, str(path), str(meta.get("sha256", "")), False, meta)
                self._cache[key] = hit
            return hit

    def resolve(self, checkpoint: str | None) -> LoadedModel:
        return self.default() if not checkpoint else self.get(Path(checkpoint))
