"""Training-side costs on this machine; prints one JSON object (and writes it with --out).

    .venv/bin/python bench/train_step.py [--config realtime] [--batch 64] [--reps 3] [--data PATH]
        [--threads 1 2] [--out bench/results/train_step.json]

Side by side in one run, per torch thread count: building one batch of windows (with and
without synthesized scene crops, each plain and with the fine-tuning recipe's augmentations,
`RECIPE`, docs/training.md), one scene-encoder pass (inference, batch 1), and one optimiser step
(forward + backward + AdamW) per part. Median seconds over `reps`. `per_step_s` adds each part's
batch (the denoiser's with a scene, the others' without) to its step, as the training loop runs
them one after the other, and `steps_per_2h` divides two hours by it. The 1-minute load average
is reported before and after: other work on the machine inflates every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch

from model.augment import RECIPE, Augmentation
from model.baseline import Baseline
from model.config import RunConfig, TrainConfig, get_config, with_overrides
from model.dataset import WindowDataset, build_cache
from model.s2fusion import S2Fusion
from model.scene_encoder import SceneEncoder

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "cmu"
PARTS = ("pae", "prior", "denoiser", "baseline")


def median_s(fn: Callable[[], object], reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(statistics.median(times), 4)


def step_fn(
    model: torch.nn.Module, part: str, batch: object, tc: TrainConfig
) -> Callable[[], object]:
    params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)

    def step() -> None:
        args = (batch, tc) if part == "baseline" else (part, batch, tc)
        loss = model.loss(*args)  # type: ignore[operator]
        opt.zero_grad()
        loss[0].backward()
        opt.step()

    return step


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="realtime")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--data", type=Path, nargs="+", default=[ASSETS])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args()
    cfg = get_config(args.config)
    aug = Augmentation.from_train(with_overrides(cfg, list(RECIPE)).train)
    with tempfile.TemporaryDirectory() as tmp:
        cache = build_cache(args.data, tmp, log=lambda m: print(m, file=sys.stderr))
    ds = WindowDataset(cache, cfg.model, val_fraction=0.0)
    rng = np.random.default_rng(0)
    out: dict[str, object] = {
        "config": cfg.name,
        "batch": args.batch,
        "window": cfg.model.window,
        "scene_points": cfg.model.scene.n_points,
        "clips": cache.num_clips,
        "frames": cache.num_frames,
        "augmentation": list(RECIPE),
        "reps": args.reps,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    for threads in args.threads:
        torch.set_num_threads(threads)
        out[f"threads_{threads}"] = _measure(cfg, ds, aug, rng, args.batch, args.reps)
    out["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    text = json.dumps(out)
    print(text)
    if args.out is not None:
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


def _measure(
    cfg: RunConfig,
    ds: WindowDataset,
    aug: Augmentation,
    rng: np.random.Generator,
    bs: int,
    reps: int,
) -> dict[str, object]:
    torch.manual_seed(0)
    res: dict[str, object] = {}
    build: dict[str, float] = {}
    for scene in (True, False):
        for name, a in (("plain", None), ("augmented", aug)):
            key = f"{'scene' if scene else 'noscene'}_{name}"
            make = partial(ds.sample, "train", bs, rng, scene=scene, augmentation=a)
            build[key] = median_s(make, reps)
    res["batch_build_s"] = build
    enc = SceneEncoder.from_config(cfg.model.scene).eval()
    one = torch.randn(1, cfg.model.scene.n_points, 3)
    with torch.no_grad():
        res["scene_encode_b1_ms"] = round(1000 * median_s(partial(enc, one), reps), 2)
    batch = ds.sample("train", bs, rng, augmentation=aug)
    model = S2Fusion(cfg.model, cfg.sampler)
    step: dict[str, float] = {}
    for part in ("pae", "prior", "denoiser"):
        step[part] = median_s(step_fn(model, part, batch, cfg.train), reps)
    base = Baseline(cfg.model, cfg.sampler)
    step["baseline"] = median_s(step_fn(base, "baseline", batch, cfg.train), reps)
    res["step_s"] = step
    per_step: dict[str, dict[str, float]] = {}
    for part in PARTS:
        kind = "scene" if part == "denoiser" and cfg.model.use_scene else "noscene"
        per_step[part] = {
            name: round(build[f"{kind}_{name}"] + step[part], 4) for name in ("plain", "augmented")
        }
    res["per_step_s"] = per_step
    res["steps_per_2h"] = {
        part: {name: int(7200 / t) for name, t in v.items()} for part, v in per_step.items()
    }
    return res


if __name__ == "__main__":
    sys.exit(main())
