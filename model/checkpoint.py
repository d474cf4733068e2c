"""Checkpoints: one `torch.save` file that is enough to rebuild the model with no other flags.

Contents: format name and version, model kind ("s2fusion" | "baseline"), the run config (model,
sampler and train sections, `model.config.RunConfig`), the
weights (state_dict: every part, the body offsets and the feature standardisation), the
normalisation statistics again in plain form, a description of the training data, free metadata,
and a content hash (sha256 over the weights' names, dtypes, shapes and bytes). Loading uses
`weights_only=True` (no pickled code) and refuses, with a message naming the file, anything
missing, corrupt, of an unknown format version, of mismatched shapes or with a wrong hash.

Version 1 files (every checkpoint written before the config split, the shipped ones included)
held one flat config; `migrate_config` maps it onto the three sections as it loads.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from model.baseline import Baseline
from model.config import RunConfig, TrainConfig
from model.s2fusion import S2Fusion

FORMAT = "s2stream-checkpoint"
VERSION = 2
READS = (1, 2)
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
    train: TrainConfig,
    data: dict[str, Any] | None = None,
    meta: dict[str, Any] | None = None,
) -> str:
    """Write the checkpoint (atomically: temp file then rename); returns the content hash.
    train: how the weights were trained (the record kept with them)."""
    path = Path(path)
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    digest = weights_hash(state)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "kind": model.kind,
        "config": RunConfig(model.cfg, model.sampling, train).to_dict(),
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
    if blob.get("version") not in READS:
        raise ValueError(
            f"{path}: checkpoint format version {blob.get('version')!r}, this code reads "
            f"{' and '.join(map(str, READS))}"
        )
    for key in ("kind", "config", "state_dict", "sha256"):
        if key not in blob:
            raise ValueError(f"{path}: checkpoint lacks {key!r}")
    cls = KINDS.get(blob["kind"])
    if cls is None:
        raise ValueError(f"{path}: unknown model kind {blob['kind']!r}; expected {sorted(KINDS)}")
    try:
        raw = blob["config"] if blob["version"] == VERSION else migrate_config(blob["config"])
        run = RunConfig.from_dict(raw)
    except ValueError as exc:
        raise ValueError(f"{path}: bad config: {exc}") from exc
    state: dict[str, Tensor] = blob["state_dict"]
    if weights_hash(state) != blob["sha256"]:
        raise ValueError(f"{path}: weights do not match the stored sha256 (corrupt file)")
    model = cls(run.model, run.sampler)
    _load_state(model, state, path)
    model.eval()
    meta = {k: v for k, v in blob.items() if k != "state_dict"}
    meta["config"] = run.to_dict()
    return model, meta


def rewrite_config(path: str | Path, run: RunConfig) -> None:
    """Store `run` as the checkpoint's config (the weights stay as they are; the architecture
    must be the one they were trained with): how settings chosen after training are written."""
    path = Path(path)
    _, meta = load_checkpoint(path)
    if run_config(meta).model != run.model:
        raise ValueError(f"{path}: the new config changes the architecture of the weights")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    blob["version"], blob["config"] = VERSION, run.to_dict()
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def run_config(meta: dict[str, Any]) -> RunConfig:
    """The run config of a checkpoint's `load_checkpoint` meta."""
    return RunConfig.from_dict(meta["config"])


# Version 1's flat config: where each key went. Sections not named here moved whole.
_TO_SAMPLER = {
    "stride": "stride",
    "use_prior": "use_prior",
    "align_hands": "align_hands",
    "align_feet": "align_feet",
    "guidance": "guidance",
    "diffusion.steps": "steps",
    "diffusion.t_start": "t_start",
    "diffusion.noise_init": "noise_init",
    "prior.temperature": "temperature",
    "scene.floor_anchor": "floor_anchor",
    "scene.cache_region": "cache_region",
}
# Experiments that did not pan out (docs/training.md): weights trained with one on cannot be
# sampled by this code; the sampling-only one (fusion) is dropped, so those files sample plainly.
_REMOVED_IF_ON = ("remove_yaw", "diffusion.standardize")
_DROPPED = ("diffusion.fusion_sigma",)


def migrate_config(old: dict[str, Any]) -> dict[str, Any]:
    """A version 1 (flat) config dict as the run config's three sections."""
    if not isinstance(old, dict):
        raise ValueError(f"expected an object, got {type(old).__name__}")
    flat = {k: dict(v) if isinstance(v, dict) else v for k, v in old.items()}
    sampler: dict[str, Any] = {}
    for key in (*_REMOVED_IF_ON, *_DROPPED, *_TO_SAMPLER):
        value = _pop(flat, key)
        if value is None:
            continue
        if key in _REMOVED_IF_ON and value:
            raise ValueError(
                f"{key} is on: those weights come from an experiment this code no longer runs"
            )
        if key in _TO_SAMPLER:
            sampler[_TO_SAMPLER[key]] = value
    train = flat.pop("train", {})
    return {"model": flat, "sampler": sampler, "train": train}


def _pop(data: dict[str, Any], dotted: str) -> Any:
    *parents, leaf = dotted.split(".")
    node = data
    for name in parents:
        node = node.get(name, {})
        if not isinstance(node, dict):
            return None
    return node.pop(leaf, None)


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
