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

from model.sampler import WindowModel, WindowRequest, WindowResult


class ModelBackend(Protocol):
    """Stateless per call: the same request gives the same result on any backend."""

    name: str

    def run(self, model: WindowModel, requests: Sequence[WindowRequest]) -> list[WindowResult]:
        """The frames each request's window publishes, in request order. Raises on failure
        (the scheduler then retries the windows one by one, to fail only the culprit)."""
        ...

    def compute_s(self) -> float | None:
        """CPU seconds the calling thread's last `run` spent computing where it ran, when that
        was not this thread (None: the caller measures its own thread)."""
        ...

    def warm_up(self, model: WindowModel) -> None:
        """Build whatever the first window would otherwise pay for (graphs, caches)."""
        ...

    def close(self) -> None: ...
