"""Checkpoints: one `torch.save` file that is enough to rebuild the model with no other flags.

Contents: format name and version, model kind ("s2fusion" | "baseline"), the config dict, the
weights (state_dict: every part, the body offsets and the feature standardisation), the
normalisation statistics again in plain form, a description of the training data, free metadata,
and a content hash (sha256 over the weights' names, dtypes, shapes and bytes). Loading uses
`weights_only=True` (no pickled code) and refuses, with a message naming the file, anything
missing, corrupt, of another format version, of mismatched shapes or with a wrong hash.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from model.baseline import Baseline
from model.config import S2FusionConfig
from model.s2fusion import S2Fusion

FORMAT = "s2stream-checkpoint"
VERSION = 1
KINDS: dict[str, type[S2Fusion] | type[Baseline]] = {"s2fusion": S2Fusion, "baseline": Baseline}


def weights_hash(state: dict[str, Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(
    path: str | Path,
    model: S2Fusion | Baseline,
    *,
    data: dict[str, Any] | None = None,
    meta: dict[str, Any] | None = None,
) -> str:
    """Write the checkpoint (atomically: temp file then rename); returns the content hash."""
    path = Path(path)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    digest = weights_hash(state)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "kind": model.kind,
        "config": model.cfg.to_dict(),
        "state_dict": state,
        "normalization": {
            "feature_mean": state["feat_mean"].tolist(),
            "feature_std": state["feat_std"].tolist(),
        },
        "data": dict(data or {}),
        "meta": dict(meta or {}),
        "sha256": digest,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return digest


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu"
) -> tuple[S2Fusion | Baseline, dict[str, Any]]:
    """The model (in eval mode) and the rest of the checkpoint (config, data, meta, sha256...)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # truncated zip, not a torch file, pickled objects: all unreadable
        raise ValueError(
            f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path}: not an s2stream checkpoint (no format {FORMAT!r})")
    if blob.get("version") != VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {blob.get('version')!r}, this code reads {VERSION}"
        )
    for key in ("kind", "config", "state_dict", "sha256"):
        if key not in blob:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    cls = KINDS.get(blob["kind"])
    if cls is None:
        raise ValueError(f"{path}: unknown model kind {blob['kind']!r}; expected {sorted(KINDS)}")
    try:
        cfg = S2FusionConfig.from_dict(blob["config"])
    except ValueError as exc:
        raise ValueError(f"{path}: bad config: {exc}") from exc
    state: dict[str, Tensor] = blob["state_dict"]
    if weights_hash(state) != blob["sha256"]:
        raise ValueError(f"{path}: weights do not match the stored sha256 (corrupt file)")
    model = cls(cfg)
    _load_state(model, state, path)
    model.eval()
    meta = {k: v for k, v in blob.items() if k != "state_dict"}
    return model, meta


def _load_state(model: nn.Module, state: dict[str, Tensor], path: Path) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{path}: weights do not fit the config: missing {missing[:5]}, unexpected "
            f"{unexpected[:5]}"
        )
    for name, value in state.items():
        if own[name].shape != value.shape:
            raise ValueError(
                f"{path}: weight {name!r} has shape {tuple(value.shape)}, the config builds "
                f"{tuple(own[name].shape)}"
            )
    model.load_state_dict(state)
