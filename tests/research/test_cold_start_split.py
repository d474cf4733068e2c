"""research/cold_start_split.py: the cold-start and full-window frames partition a stream."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import load_checkpoint, save_checkpoint
from model.config import tiny
from model.eval_batch import apply
from model.evaluate import evaluate_clips, load_ground_truth
from model.s2fusion import S2Fusion
from research.cold_start_split import SERVICE, split_errors
from tests.model.model_helpers import CMU, one_thread  # noqa: F401


def test_split_partitions_the_streamed_frames(tmp_path: Path) -> None:
    torch.manual_seed(0)
    run = tiny()
    save_checkpoint(tmp_path / "m.pt", S2Fusion(run.model, run.sampler), train=run.train)
    clip = load_ground_truth(CMU / "02_01.amc.gz", 30.0, CMU / "02.asf")
    first = slice(0, 10)
    short = dataclasses.replace(
        clip,
        joints=clip.joints[first],
        local_rot=clip.local_rot[first],
        tracker_pos=clip.tracker_pos[first],
        tracker_quat=clip.tracker_quat[first],
    )
    split = split_errors(tmp_path / "m.pt", [clip])
    model, _ = load_checkpoint(tmp_path / "m.pt")
    apply(model, SERVICE)
    (res,) = evaluate_clips(model, [clip], mode="streaming", settings=SERVICE)
    n, total = model.cfg.window - 1, clip.num_frames
    assert split["cold_mm"] is not None and split["warm_mm"] is not None
    whole = (n * split["cold_mm"] + (total - n) * split["warm_mm"]) / total
    assert np.isclose(whole, res.metrics["mpjpe_mm"], atol=0.02)
    only_cold = split_errors(tmp_path / "m.pt", [short])  # shorter than the window
    assert only_cold["warm_mm"] is None and only_cold["cold_mm"] is not None
