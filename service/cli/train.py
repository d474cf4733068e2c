"""`s2stream train`: train the model's parts (or the baseline) on mocap files.

s2stream train all --data ../shared/data/mocap --config realtime --out runs/rt --steps 2000
s2stream train denoiser --data clips/ --out runs/rt --resume
s2stream train baseline --data clips/ --out runs/ft --config checkpoints/baseline.pt \
    --init-from checkpoints/baseline.pt --steps 500 --set train.mirror=0.5
s2stream train --recipe s2fusion --data ../shared/data/mocap/bandai-namco-* --out runs/shipped
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from model.config import RunConfig
    from model.train import LoopSettings

PARTS = ("prior", "pae", "denoiser", "baseline", "all")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train the S²Fusion parts or the baseline on mocap files",
        description="Train one part of the model (pae, prior, denoiser), the regression "
        "baseline, or all of them in order (pae → prior → denoiser → baseline). Mocap is read and "
        "retargeted once into a cache; windows get random world yaw/height and synthesized "
        "scenes, and with --set train.mirror=... etc. mirroring, body scale, time warping and "
        "tracker noise (docs/training.md). Checkpoints, optimizer state and a loss history "
        "(history.jsonl) go to --out; --resume continues from them.",
    )
    p.add_argument("part", choices=PARTS, nargs="?", help="what to train (or give --recipe)")
    p.add_argument(
        "--recipe",
        default=None,
        metavar="NAME",
        help="replay a shipped run's stages instead (recipes/NAME.py: s2fusion, baseline, "
        "full_200, no_scene_200, no_pae_200) into OUT/NAME; --config, --set, --steps, --resume "
        "and the part do not apply (the recipe says them; a rerun continues where it stopped)",
    )
    p.add_argument(
        "--data", type=Path, nargs="+", required=True, help="mocap files or folders (recursive)"
    )
    p.add_argument("--asf", type=Path, default=None, help="ASF skeleton for .amc files")
    p.add_argument(
        "--config",
        default="realtime",
        help="model configuration: realtime, paper, tiny, or a checkpoint file whose config is "
        "taken (to fine-tune a shipped model as it was configured; default: %(default)s)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (checkpoints, history)")
    p.add_argument("--steps", type=int, default=None, help="steps per part (default: the config's)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the config's")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--seed", type=int, default=0, help="seed for data, split and init")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="default: cpu")
    p.add_argument(
        "--val-fraction",
        type=float,
        default=0.1,
        help="share of clips held out for validation, split by clip (default: %(default)s)",
    )
    p.add_argument(
        "--stride", type=int, default=10, help="frames between training windows (default: 10)"
    )
    p.add_argument("--cache", type=Path, default=None, help="cache folder (default: OUT/cache)")
    p.add_argument("--workers", type=int, default=1, help="processes reading mocap (default: 1)")
    p.add_argument(
        "--data-threads",
        type=int,
        default=0,
        help="threads building batches ahead of the step (default: 0, inline; try 4 on a GPU)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a config setting (repeatable): model.use_scene=false for an ablation, "
        "train.mirror=0.5 for an augmentation, sampler.t_start=40; dotted keys reach sections. "
        "On --resume only train.* and sampler.* settings apply (to the run's own config): the "
        "architecture is fixed with the weights",
    )
    p.add_argument(
        "--init-from",
        type=Path,
        default=None,
        metavar="CKPT",
        help="start a fresh run from this checkpoint: an S²Fusion with --init-parts copied (e.g. "
        "an ablation's denoiser on the full model's PAE and prior), or a baseline copied whole; "
        "copied parts that this call trains are fine-tuned for --steps more steps with a fresh "
        "optimizer",
    )
    p.add_argument(
        "--init-parts",
        default="pae,prior",
        help="comma-separated parts copied by --init-from: pae, prior, denoiser (default: "
        "%(default)s)",
    )
    p.add_argument("--log-every", type=int, default=20, help="steps between progress lines")
    p.add_argument("--val-every", type=int, default=200, help="steps between validations")
    p.add_argument("--ckpt-every", type=int, default=500, help="steps between checkpoints")
    p.add_argument(
        "--snapshot-every",
        type=int,
        default=0,
        help="also keep the weights every this many steps as OUT/snapshots/KIND-PART-STEP.pt "
        "(for weight averaging; default 0: none)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from model.config import with_overrides
    from model.dataset import WindowDataset, build_cache
    from model.train import train

    if args.snapshot_every < 0:
        raise ValueError(f"--snapshot-every must be >= 0, got {args.snapshot_every}")
    for name in ("steps", "batch_size", "workers", "stride", "log_every", "val_every", "threads"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if (args.part is None) == (args.recipe is None):
        raise ValueError("give the part to train or --recipe NAME (not both)")
    if args.recipe is not None:
        return _run_recipe(args)
    cfg = with_overrides(_base_config(args.config), args.overrides)
    init_parts = tuple(x.strip() for x in args.init_parts.split(",") if x.strip())
    unknown = sorted(set(init_parts) - {"pae", "prior", "denoiser"})
    if unknown:
        raise ValueError(f"--init-parts: unknown part(s) {unknown}; expected pae, prior, denoiser")
    if args.init_from is not None and not args.init_from.is_file():
        raise ValueError(f"--init-from: no checkpoint at {args.init_from}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cache = build_cache(
        args.data, args.cache or args.out / "cache", asf=args.asf, workers=args.workers
    )
    data = WindowDataset(
        cache, cfg.model, val_fraction=args.val_fraction, seed=args.seed, stride=args.stride
    )
    result = train(
        args.part,
        data,
        cfg,
        args.out,
        resume=args.resume,
        seed=args.seed,
        device=args.device,
        steps=args.steps,
        batch_size=args.batch_size,
        loop=_loop(args),
        init_from=args.init_from,
        init_parts=init_parts,  # checked above
        overrides=args.overrides,
    )
    for kind, path in result.checkpoints.items():
        print(f"{kind}: {path}")
    return 0


def _loop(args: argparse.Namespace) -> LoopSettings:
    from model.train import LoopSettings

    return LoopSettings(
        log_every=args.log_every,
        val_every=args.val_every,
        ckpt_every=args.ckpt_every,
        snapshot_every=args.snapshot_every,
        data_threads=max(0, args.data_threads),
    )


def _run_recipe(args: argparse.Namespace) -> int:
    import torch

    from model.dataset import WindowDataset, build_cache
    from model.recipe import RecipeRun, load_recipe, run_recipe

    recipe = load_recipe(args.recipe)
    if args.overrides or args.steps is not None or args.resume or args.init_from is not None:
        raise ValueError("--recipe says its own --set, --steps, --resume and --init-from")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cache = build_cache(
        args.data, args.cache or args.out / "cache", asf=args.asf, workers=args.workers
    )
    data = WindowDataset(
        cache,
        recipe.config().model,
        val_fraction=args.val_fraction,
        seed=args.seed,
        stride=args.stride,
    )
    how = RecipeRun(data, args.out, loop=_loop(args), seed=args.seed)
    print(f"{recipe.kind}: {run_recipe(recipe, how)}")
    return 0


def _base_config(name: str) -> RunConfig:
    """A named configuration, or the one stored in a checkpoint file."""
    from model.config import get_config

    if name.endswith(".pt"):
        from model.checkpoint import load_checkpoint

        if not Path(name).is_file():
            raise ValueError(f"--config: no checkpoint at {name}")
        from model.checkpoint import run_config

        return run_config(load_checkpoint(name)[1])
    return get_config(name)
