"""What the window-level probes (denoiser_probe, cold_start_depth) share: their checkpoint, corpus
and split options, and loading the S²Fusion model, the optional baseline and the validation
windows of the split the model was trained on."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from model.baseline import Baseline
from model.checkpoint import load_checkpoint
from model.dataset import WindowDataset, build_cache
from model.s2fusion import S2Fusion


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/s2fusion.pt"))
    p.add_argument("--baseline", type=Path, help="baseline checkpoint to compare")
    p.add_argument("--data", nargs="+", required=True, help="the training corpus (for its split)")
    p.add_argument("--cache", type=Path, default=Path("/tmp/s2cache"), help="motion cache folder")
    p.add_argument("--val-fraction", type=float, default=0.1, help="as the checkpoint was trained")
    p.add_argument("--seed", type=int, default=0, help="split seed, as the checkpoint was trained")


def load_inputs(
    p: argparse.ArgumentParser, args: argparse.Namespace
) -> tuple[S2Fusion, dict[str, Any], Baseline | None, WindowDataset]:
    """(model, its checkpoint's metadata, baseline or None, dataset); p.error on a wrong kind of
    checkpoint or when the split is not the one the checkpoint recorded."""
    model, meta = load_checkpoint(args.checkpoint)
    if not isinstance(model, S2Fusion):
        p.error(f"{args.checkpoint} is not an S²Fusion checkpoint")
    base = None
    if args.baseline is not None:
        base, _ = load_checkpoint(args.baseline)
        if not isinstance(base, Baseline):
            p.error(f"{args.baseline} is not a baseline checkpoint")
    cache = build_cache(args.data, args.cache)
    data = WindowDataset(
        cache, model.cfg, val_fraction=args.val_fraction, seed=args.seed, stride=10
    )
    trained = meta.get("data", {}).get("val_clips")
    ours = data.describe()["val_clips"]
    if trained is not None and sorted(trained) != sorted(ours):  # type: ignore[arg-type]
        p.error("this split is not the checkpoint's validation split: check --val-fraction/--seed")
    return model, meta, base, data
