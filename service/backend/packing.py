"""Window requests and results as they cross to another process: tensors as numpy arrays (numpy
pickles about ten times faster than torch's storages), dataclasses field by field."""

from __future__ import annotations

import dataclasses
import io
from typing import Any, NamedTuple

import torch


class _Array(NamedTuple):
    array: Any  # np.ndarray


class _Data(NamedTuple):
    cls: type
    fields: dict[str, Any]


def pack(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return _Array(obj.detach().cpu().numpy())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: pack(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        return _Data(type(obj), fields)
    if isinstance(obj, list):
        return [pack(x) for x in obj]
    return obj


def unpack(obj: Any) -> Any:
    if isinstance(obj, _Array):  # arrays Ray hands over are read-only views of its store
        a = obj.array
        return torch.from_numpy(a if a.flags.writeable else a.copy())
    if isinstance(obj, _Data):
        return obj.cls(**{k: unpack(v) for k, v in obj.fields.items()})
    if isinstance(obj, list):
        return [unpack(x) for x in obj]
    return obj


def model_bytes(model: Any) -> bytes:
    """The model as `torch.save` bytes. Sent as an object, torch's multiprocessing reductions would
    move every parameter into shared memory and keep a file descriptor open per tensor for as
    long as the model lives (hundreds per model: a long-lived service or a test run creating
    many runs out of descriptors)."""
    buf = io.BytesIO()
    torch.save(model, buf)
    return buf.getvalue()


def load_model(data: bytes) -> Any:
    """The model `model_bytes` wrote, in eval mode."""
    return torch.load(io.BytesIO(data), weights_only=False).eval()
