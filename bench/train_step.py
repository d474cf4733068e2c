"""Training-side costs on this machine; prints one JSON object.

    .venv/bin/python bench/train_step.py [--config realtime] [--batch 64] [--reps 3] [--data PATH]

Side by side in one run, with torch threads 1 and 2: building one batch of windows (with and
without synthesized scene crops), one scene-encoder pass (inference, batch 1, and training batch),
and one optimiser step (forward + backward + AdamW) per part. Median seconds over `reps`. The
1-minute load average is reported: other work on the machine inflates every figure.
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
from pathlib import Path

import numpy as np
import torch

from model.baseline import Baseline
from model.config import get_config
from model.dataset import WindowDataset, build_cache
from model.s2fusion import S2Fusion
from model.scene_encoder import SceneEncoder

ASSETS = Path(__file__).resolve().parents[1] / "assets" / "cmu"


def median_s(fn: Callable[[], object], reps: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return round(statistics.median(times), 4)


def step_fn(model: torch.nn.Module, part: str, batch: object) -> Callable[[], object]:
    params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)

    def step() -> None:
        loss = model.loss(batch) if part == "baseline" else model.loss(part, batch)  # type: ignore[operator]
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
    args = ap.parse_args()
    cfg = get_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        cache = build_cache(args.data, tmp, log=lambda m: print(m, file=sys.stderr))
    ds = WindowDataset(cache, cfg, val_fraction=0.0)
    rng = np.random.default_rng(0)
    out: dict[str, object] = {
        "config": cfg.name,
        "batch": args.batch,
        "window": cfg.window,
        "scene_points": cfg.scene.n_points,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    for threads in (1, 2):
        torch.set_num_threads(threads)
        torch.manual_seed(0)
        res: dict[str, float] = {}
        res["batch_build_scene_s"] = median_s(
            lambda: ds.sample("train", args.batch, rng), args.reps
        )
        res["batch_build_noscene_s"] = median_s(
            lambda: ds.sample("train", args.batch, rng, scene=False), args.reps
        )
        enc = SceneEncoder.from_config(cfg.scene).eval()
        one = torch.randn(1, cfg.scene.n_points, 3)
        with torch.no_grad():
            res["scene_encode_b1_ms"] = round(
                1000 * median_s(lambda e=enc, x=one: e(x), args.reps), 2
            )
        batch = ds.sample("train", args.batch, rng)
        model = S2Fusion(cfg)
        for part in ("pae", "prior", "denoiser"):
            res[f"step_{part}_s"] = median_s(step_fn(model, part, batch), args.reps)
        res["step_baseline_s"] = median_s(step_fn(Baseline(cfg), "baseline", batch), args.reps)
        out[f"threads_{threads}"] = res
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
