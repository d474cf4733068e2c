"""Training batches built ahead of the step by worker processes, in step order.

A GPU step of these small networks takes milliseconds, while a batch (FK, trackers, features,
and for the denoiser a synthesized scene per window, mostly Python) takes seconds on one core:
the machine's cores must build batches in parallel. Threads do not (the scene synthesis holds
the GIL), so workers are forked processes (`torch.utils.data.DataLoader`); they inherit the
dataset's arrays without copying them. Each batch is still made by `make(step)` alone (its own
seeded generator), so the sequence is the one built inline, whichever worker builds it.

Batches cross to the training process as tensors in shared memory (/dev/shm), or, where that
is too small for the batches in flight (a container's default is 64 MiB), as numpy arrays
through the workers' pipes: slower, but it cannot run out.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from model.batch import Batch

SHM = Path("/dev/shm")
Arrays = dict[str, np.ndarray | None]


def to_arrays(batch: Batch) -> Arrays:
    """A batch's fields as numpy arrays (None kept): what pickles without shared memory."""
    out: Arrays = {}
    for f in dataclasses.fields(batch):
        value = getattr(batch, f.name)
        out[f.name] = None if value is None else value.numpy()
    return out


def from_arrays(arrays: Arrays) -> Batch:
    fields = {k: None if v is None else torch.from_numpy(v) for k, v in arrays.items()}
    return Batch(**fields)  # type: ignore[arg-type]  # the fields to_arrays took


def nbytes(batch: Batch) -> int:
    """The bytes of a batch's tensors."""
    return sum(a.nbytes for a in to_arrays(batch).values() if a is not None)


def shared_memory_fits(nbytes: int, shm: Path = SHM) -> bool:
    """True when shared memory has room for `nbytes` with a quarter to spare."""
    try:
        return shutil.disk_usage(shm).free >= 1.25 * nbytes
    except OSError:
        return False


class _StepBatches(Dataset[Batch | Arrays]):
    """Item i: the batch of the i-th step of `steps` (as arrays when `via_pipe`)."""

    def __init__(self, make: Callable[[int], Batch], steps: range, via_pipe: bool) -> None:
        self.make, self.steps, self.via_pipe = make, steps, via_pipe

    def __len__(self) -> int:
        return len(self.steps)

    def __getitem__(self, i: int) -> Batch | Arrays:
        batch = self.make(self.steps[i])
        return to_arrays(batch) if self.via_pipe else batch


def _as_is(item: Any) -> Any:
    """No collation: the default would turn the arrays into (shared-memory) tensors."""
    return item


def prefetched(
    make: Callable[[int], Batch],
    steps: range,
    workers: int,
    ahead: int = 2,
    *,
    batch_bytes: int | None = None,
    via_pipe: bool | None = None,
) -> Iterator[Batch]:
    """The batches of `steps` in order, built by `workers` forked processes, each holding up to
    `ahead` batches ready. via_pipe: send arrays through the pipes (None: only when shared
    memory cannot hold every batch in flight, `batch_bytes` each). Closing the iterator stops
    the workers."""
    if workers <= 0:
        raise ValueError(f"workers must be positive, got {workers}")
    if "fork" not in multiprocessing.get_all_start_methods():
        raise ValueError("batch workers need the 'fork' start method (Linux)")
    if via_pipe is None:
        in_flight = workers * (max(1, ahead) + 1) * (batch_bytes or 0)
        via_pipe = not shared_memory_fits(in_flight)
    loader = DataLoader(
        _StepBatches(make, steps, via_pipe),
        batch_size=None,  # each item is already a batch (passed on as it is)
        shuffle=False,
        num_workers=workers,
        collate_fn=_as_is,
        prefetch_factor=max(1, ahead),
        multiprocessing_context="fork",
    )
    for item in loader:
        yield from_arrays(item) if isinstance(item, dict) else item
