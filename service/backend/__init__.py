"""Model backends: what runs the window model for the service's scheduler (`service/worker.py`).

The scheduler, admission and every session's window state stay in the service process; a backend
only turns window requests into the frames they publish, and keeps nothing between calls that
changes a result (a cache of encoded scene crops at most).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from service.backend.base import BackendUnavailable, ModelBackend
from service.backend.inprocess import InProcessBackend
from service.backend.process import ProcessBackend

if TYPE_CHECKING:
    from service.backend.ray_serve import RayOptions

BACKENDS = ("inprocess", "process", "ray")


def make_backend(
    kind: str,
    *,
    runtime: str = "torch",
    threads: int = 1,
    cache_dir: Path | None = None,
    workers: int = 1,
    ray: RayOptions | None = None,
) -> ModelBackend:
    """The backend the `model_backend` setting names (Ray: `service.backend.ray_serve`, imported
    only when named)."""
    if kind == "inprocess":
        return InProcessBackend(runtime=runtime, threads=threads, cache_dir=cache_dir)
    if kind == "process":
        return ProcessBackend(
            workers=workers, runtime=runtime, threads=threads, cache_dir=cache_dir
        )
    if kind == "ray":
        from service.backend.ray_serve import RayBackend

        return RayBackend(ray, runtime=runtime, threads=threads, cache_dir=cache_dir)
    raise ValueError(f"unknown model backend {kind!r}; accepted: {', '.join(BACKENDS)}")


__all__ = [
    "BACKENDS",
    "BackendUnavailable",
    "InProcessBackend",
    "ModelBackend",
    "ProcessBackend",
    "make_backend",
]
