"""Streaming at the service settings (stride 1, K 1, no guidance) on Bandai validation clips:
MPJPE (mm) of the frames published from cold-start windows (the first N − 1 frames of a clip,
whose window is padded by repeating the first frame) and of the frames published from full
windows (the steady state of a running session).

    .venv/bin/python -m research.cold_start_split CHECKPOINT [CHECKPOINT ...] [--clips 16] \
        --data ../shared/data/mocap/bandai-namco-1 ../shared/data/mocap/bandai-namco-2

Prints one JSON object. The clips are a seeded draw from the validation clips recorded in the
first checkpoint, read from the Bandai folders given with --data.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.eval_batch import InferenceSettings, apply
from model.evaluate import GroundTruth, evaluate_clips, load_ground_truth, val_files

SERVICE = InferenceSettings(stride=1, steps=1, guidance=False)


def split_errors(path: Path, clips: list[GroundTruth]) -> dict[str, float | None]:
    """Mean per-frame MPJPE of the cold-start frames and of the rest (None where there are none)."""
    model, _ = load_checkpoint(path)
    apply(model, SERVICE)
    n = model.cfg.window - 1
    cold: list[np.ndarray] = []
    warm: list[np.ndarray] = []
    for r in evaluate_clips(model, clips, mode="streaming", settings=SERVICE):
        e = np.linalg.norm(r.pred_joints - r.gt_joints, axis=-1).mean(-1) * 1000.0
        cold.append(e[:n])
        warm.append(e[n:])
    return {"cold_mm": _mean(cold), "warm_mm": _mean(warm)}


def _mean(parts: list[np.ndarray]) -> float | None:
    values = np.concatenate(parts) if parts else np.zeros(0)
    return round(float(values.mean()), 2) if len(values) else None


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--clips", type=int, default=16, help="validation clips drawn (seed 4)")
    p.add_argument(
        "--data", type=Path, nargs="+", required=True,
        help="the Bandai corpus folders the checkpoint was trained on (bandai-namco-1 and -2)",
    )  # fmt: skip
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    first, meta = load_checkpoint(args.checkpoints[0])
    files = val_files(args.data, meta["data"]["val_clips"])
    pick = np.random.default_rng(4).choice(len(files), min(args.clips, len(files)), replace=False)
    clips = [load_ground_truth(files[i], 30.0, None) for i in pick]
    window = first.cfg.window
    frames = sum(c.num_frames for c in clips)
    cold = sum(min(c.num_frames, window - 1) for c in clips)
    result = {
        "bench": "cold_start_split",
        "settings": {"stride": 1, "steps": 1, "guidance": False},
        "clips": len(clips),
        "frames": frames,
        "cold_start_frames": cold,
        "models": {str(path): split_errors(path, clips) for path in args.checkpoints},
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
