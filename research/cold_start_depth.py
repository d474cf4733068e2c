"""How the error of a stream's first frames depends on how much history the window holds.

Validation windows are drawn as a stream's cold start sees them: k real frames at the window's
end, the frames before repeating the first of them (padding; `WindowDataset.batch(pad=)`). For
each k, the FK joint error (MPJPE and lower-body PE, mm, head-relative) of the window's last
`--last` frames (the ones a streaming run publishes) is measured for:

- S²Fusion's sampler with the padding masked, as the streaming sampler masks it (guidance off);
- the same with the prior's sample replaced by the baseline's prediction (a far better x_t:
  what a better prior could give the denoiser at most), when a baseline is given;
- the prior alone (z = 0) and the baseline regressor, when given.

    .venv/bin/python -m research.cold_start_depth --checkpoint checkpoints/s2fusion.pt \
        --baseline checkpoints/baseline.pt \
        --data ../shared/data/mocap/bandai-namco-1 ../shared/data/mocap/bandai-namco-2

Prints one JSON object. About a minute per k on one CPU thread.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from model.baseline import Baseline
from model.batch import Batch
from model.dataset import WindowDataset
from model.guidance import fk_positions
from model.metrics import LOWER_JOINTS
from model.s2fusion import S2Fusion
from research.probe_inputs import add_arguments, load_inputs

Errors = dict[str, float]


def _errors(model: S2Fusion, motion: Tensor, target: Tensor, last: int) -> Errors:
    e = (fk_positions(motion, model.offsets)[:, -last:] - target).norm(dim=-1) * 1000.0
    lower = e[..., list(LOWER_JOINTS)].mean()
    return {"mpjpe_mm": round(float(e.mean()), 2), "lower_pe_mm": round(float(lower), 2)}


def _sample(model: S2Fusion, b: Batch, seed: int) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    sp = model.sampling.unguided()
    return model.sample(b.features, b.scene_points, generator=g, sampling=sp, valid=b.mask)


def _one_depth(
    model: S2Fusion, b: Batch, baseline: Baseline | None, last: int, seed: int
) -> dict[str, Errors]:
    with torch.inference_mode():
        target = fk_positions(b.motion, model.offsets)[:, -last:]
        row = {"s2fusion": _errors(model, _sample(model, b, seed), target, last)}
        cond, _ = model.condition(b.features)
        z0 = torch.zeros(b.batch_size, model.prior.latent_dim)
        row["prior_mean"] = _errors(model, model.prior.decode(z0, cond), target, last)
        if baseline is None:
            return row
        pred = baseline.sample(b.features, None)
        row["baseline"] = _errors(model, pred, target, last)
        real = model.prior.sample
        model.prior.sample = lambda c, g, start, temp: pred[:, start:]  # type: ignore[method-assign]
        try:
            row["s2fusion_from_baseline"] = _errors(model, _sample(model, b, seed), target, last)
        finally:
            model.prior.sample = real  # type: ignore[method-assign]
    return row


def depth_rows(
    model: S2Fusion,
    data: WindowDataset,
    baseline: Baseline | None,
    ks: Sequence[int],
    windows: int,
    last: int,
    seed: int,
) -> dict[str, dict[str, Errors]]:
    """{k: {row: errors}} over `windows` validation windows per k (a fresh seeded draw each)."""
    n = model.cfg.window
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, Errors]] = {}
    for k in ks:
        if not 1 <= k <= n:
            raise ValueError(f"k must be in [1, {n}], got {k}")
        pick = rng.choice(len(data.val.clip), min(windows, len(data.val.clip)), replace=False)
        pad = np.full(len(pick), n - k)
        clips, starts = data.val.clip[pick], data.val.start[pick]
        b = data.batch(clips, starts, rng, scene=True, augment=False, pad=pad)
        out[str(k)] = _one_depth(model, b, baseline, last, seed)
        print(f"[depth] k {k}: {out[str(k)]}", file=sys.stderr, flush=True)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_arguments(p)
    p.add_argument("--k", default="10,30,60,120", help="real frames in the window (comma list)")
    p.add_argument("--windows", type=int, default=96, help="validation windows per k")
    p.add_argument("--last", type=int, default=10, help="frames scored at each window's end")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model, meta, base, data = load_inputs(p, args)
    if not 1 <= args.last <= model.cfg.window:
        p.error(f"--last must be in [1, {model.cfg.window}]")
    try:
        ks = [int(k) for k in args.k.split(",")]
        rows = depth_rows(model, data, base, ks, args.windows, args.last, 5)
    except ValueError as e:
        p.error(str(e))
    result = {
        "bench": "cold_start_depth",
        "checkpoint": str(args.checkpoint),
        "steps": meta.get("meta", {}).get("steps"),
        "baseline": str(args.baseline) if args.baseline else None,
        "windows_per_k": args.windows,
        "last_frames": args.last,
        "by_real_frames": rows,
    }
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
