"""`ModelBackend`: one call runs one batch of windows and returns what each publishes.

A request (`model.sampler.WindowRequest`) carries everything its window needs: the tracker
features, the known frames for inpainting, the padding mask, the scene crop and its key, the
window's seed (derived from the session's seed and the window's index) and the settings in its
batch key. The reply (`model.sampler.WindowResult`) carries the frames to publish. Requests of one
call share a batch key; the session's sampler commits each result to its own state afterwards.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from model.sampler import WindowModel, WindowRequest, WindowResult


class BackendUnavailable(RuntimeError):
    """No one runs the model now (every replica gone, the cluster unreachable): the session waits
    for it to come back instead of failing (its frames meanwhile are dropped)."""


class ModelBackend(Protocol):
    """Stateless per call: the same request gives the same result on any backend."""

    name: str
    # True: the backend cuts scene crops from the requests' recipes itself (it holds the scenes,
    # `add_scene`), so the sampler sends the recipe only; False: requests carry their crops.
    cuts_scene: bool

    def run(self, model: WindowModel, requests: Sequence[WindowRequest]) -> list[WindowResult]:
        """The frames each request's window publishes, in request order. Raises on failure
        (the scheduler then retries the windows one by one, to fail only the culprit)."""
        ...

    def add_scene(self, key: str, points: np.ndarray) -> None:
        """Make a scene's points (P, 3) reachable by its content hash `key` where the model runs
        (cheap: no remote call; a backend that does not cut crops ignores it)."""
        ...

    def retried(self) -> bool:
        """Whether the calling thread's last `run` was retried after a fault of where it ran
        (its frames carry the `model_restart` flag)."""
        ...

    def health(self) -> str | None:
        """Why the backend cannot run windows now (None: it can). Never blocks."""
        ...

    def compute_s(self) -> float | None:
        """CPU seconds the calling thread's last `run` spent computing where it ran, when that
        was not this thread (None: the caller measures its own thread)."""
        ...

    def warm_up(self, model: WindowModel) -> None:
        """Build whatever the first window would otherwise pay for (graphs, caches)."""
        ...

    def close(self) -> None: ...
