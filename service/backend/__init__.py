"""Model backends: what runs the window model for the service's scheduler (`service/worker.py`).

The scheduler, admission and every session's window state stay in the service process; a backend
only turns window requests into the frames they publish, and keeps nothing between calls that
changes a result (a cache of encoded scene crops at most).
"""

from pathlib import Path

from service.backend.base import ModelBackend
from service.backend.inprocess import InProcessBackend
from service.backend.process import ProcessBackend

BACKENDS = ("inprocess", "process")


def make_backend(
    kind: str,
    *,
    runtime: str = "torch",
    threads: int = 1,
    cache_dir: Path | None = None,
    workers: int = 1,
) -> ModelBackend:
    """The backend the `model_backend` setting names."""
    if kind == "inprocess":
        return InProcessBackend(runtime=runtime, threads=threads, cache_dir=cache_dir)
    if kind == "process":
        return ProcessBackend(
            workers=workers, runtime=runtime, threads=threads, cache_dir=cache_dir
        )
    raise ValueError(f"unknown model backend {kind!r}; accepted: {', '.join(BACKENDS)}")


__all__ = ["BACKENDS", "InProcessBackend", "ModelBackend", "ProcessBackend", "make_backend"]
