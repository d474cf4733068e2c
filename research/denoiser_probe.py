"""Does the denoiser use its noisy input? Window-level probes on validation windows.

For N validation windows (whole 120-frame windows of the checkpoint's own validation clips, no
augmentation, the synthesized evaluation scene), the FK joint error (MPJPE, mm; over the window
and on its last frame, the one streaming publishes) of:

- the prior alone: a sample (z ~ N(0, I)) and its mean (z = 0);
- the denoiser after one step from the prior's sample noised to t (Algorithm 1 with K = 1);
- the denoiser from the ground truth noised to t, and from pure Gaussian input at the same t:
  a denoiser that uses x_t does much better on the first; one that ignores x_t does the same;
  beside them the noised ground truth itself (rescaled), what copying x_t would give;
- the whole sampler at the checkpoint's own settings (guidance off);
- the baseline regressor, when given.

    .venv/bin/python -m research.denoiser_probe --checkpoint checkpoints/s2fusion.pt \
        --baseline checkpoints/baseline.pt \
        --data ../shared/data/mocap/bandai-namco-1 ../shared/data/mocap/bandai-namco-2

Prints one JSON object. Runs in about a minute on one CPU thread.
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
from model.dataset import WindowDataset
from model.guidance import fk_positions
from model.s2fusion import S2Fusion
from research.probe_inputs import add_arguments, load_inputs


def _errors(model: S2Fusion, motion: Tensor, target: Tensor) -> dict[str, float]:
    e = (fk_positions(motion, model.offsets) - target).norm(dim=-1) * 1000.0
    last = e[:, -1].mean()
    return {"window_mm": round(float(e.mean()), 1), "last_frame_mm": round(float(last), 1)}


def probe(
    model: S2Fusion,
    data: WindowDataset,
    baseline: Baseline | None,
    windows: int,
    ts: Sequence[int],
    seed: int,
) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(data.val.clip), min(windows, len(data.val.clip)), replace=False)
    batch = data.batch(data.val.clip[pick], data.val.start[pick], rng, scene=True, augment=False)
    g = torch.Generator().manual_seed(seed)
    out: dict[str, object] = {"windows": len(pick)}
    with torch.inference_mode():
        target = fk_positions(batch.motion, model.offsets)
        cond, _ = model.condition(batch.features)
        scene = model.encode_scene(batch.scene_points)
        prior = model.prior.sample(cond, g)
        z0 = torch.zeros(len(pick), model.prior.latent_dim)
        out["prior_sample"] = _errors(model, prior, target)
        out["prior_mean"] = _errors(model, model.prior.decode(z0, cond), target)
        rows = {}
        for t in ts:
            tt = torch.full((len(pick),), t, dtype=torch.long)

            def denoise(x_t: Tensor, tt: Tensor = tt) -> dict[str, float]:
                return _errors(model, model.denoiser(x_t, tt, cond, scene), target)

            def noised(motion: Tensor, tt: Tensor = tt) -> Tensor:
                noise = torch.randn(motion.shape, generator=g)
                return model.diffusion.q_sample(motion, tt, noise)

            truth_t = noised(batch.motion)
            rows[str(t)] = {
                "from_prior": denoise(noised(prior)),
                "from_ground_truth": denoise(truth_t),
                "from_gaussian": denoise(torch.randn(prior.shape, generator=g)),
                # x̃ = x_t/√ᾱ_t itself: what a denoiser that only copied its input would get
                "copy_of_noised_ground_truth": _errors(
                    model,
                    truth_t / model.diffusion.alpha_bar[t].sqrt(),
                    target,
                ),
            }
        out["denoiser_one_step_at_t"] = rows
        sp = model.sampling.unguided()
        out["sampler"] = {
            "settings": {
                "t_start": sp.t_start,
                "steps": sp.steps,
                "noise_init": sp.noise_init,
                "guidance": False,
            },
            **_errors(
                model,
                model.sample(batch.features, batch.scene_points, generator=g, sampling=sp),
                target,
            ),
        }
        if baseline is not None:
            out["baseline"] = _errors(model, baseline.sample(batch.features, None), target)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_arguments(p)
    p.add_argument("--windows", type=int, default=128, help="validation windows probed")
    p.add_argument("--t", default="1,10,25,50,100,200,400", help="timesteps probed")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model, meta, base, data = load_inputs(p, args)
    ts = [int(t) for t in args.t.split(",")]
    result = {
        "bench": "denoiser_probe",
        "checkpoint": str(args.checkpoint),
        "steps": meta.get("meta", {}).get("steps"),
        "baseline": str(args.baseline) if args.baseline else None,
        **probe(model, data, base, args.windows, ts, 1),
    }
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
