"""Batched evaluation (`model.eval_batch`): lockstep batches equal the per-clip sampler runs;
inference overrides are applied to the model and bad keys are refused."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from model.baseline import Baseline
from model.config import tiny
from model.eval_batch import (
    OVERRIDE_KEYS,
    ClipJob,
    InferenceSettings,
    apply,
    parse_overrides,
    run_batched,
)
from model.evaluate import GroundTruth, clip_scene, load_ground_truth
from model.s2fusion import S2Fusion
from model.sampler import run_offline
from service.cli import evaluate as cli_evaluate
from tests.model.model_helpers import one_thread  # noqa: F401

CLIP = Path(__file__).resolve().parents[2] / "assets" / "cmu" / "02_01.amc.gz"


@pytest.fixture(scope="module")
def clips() -> list[GroundTruth]:
    """Three pieces of one clip, of lengths that end mid-stride and on a stride."""
    gt = load_ground_truth(CLIP, 30.0)
    pieces = [(0, 22), (20, 40), (60, 86)]
    return [
        GroundTruth(
            f"piece{i}",
            gt.joints[a:b],
            gt.local_rot[a:b],
            gt.tracker_pos[a:b],
            gt.tracker_quat[a:b],
        )
        for i, (a, b) in enumerate(pieces)
    ]


def _jobs(clips: list[GroundTruth], with_scene: bool) -> list[ClipJob]:
    return [
        ClipJob(c.tracker_pos, c.tracker_quat, clip_scene(c) if with_scene else None) for c in clips
    ]


# Batched rows differ from single ones only by float32 rounding (other matmul blocking): about
# 1e-6 per window, carried on through the kept (inpainted) frames of the following windows and
# grown where a random tiny model's 6D output is nearly degenerate. Another seed moves them ~1.
ROUNDING_JOINTS_M = 1e-4
ROUNDING_ROT = 1e-3


@pytest.mark.parametrize("stride", [None, 16])  # the config's 4 (streaming) and the window
def test_batched_equals_unbatched(clips: list[GroundTruth], stride: int | None) -> None:
    torch.manual_seed(0)
    model = S2Fusion(tiny()).eval()  # guidance on: penetration and phase
    settings = InferenceSettings(stride=stride)
    jobs = _jobs(clips, with_scene=True)
    done: list[int] = []
    batched = run_batched(
        model, jobs, settings, seed=5, batch=2, on_done=lambda i, _: done.append(i)
    )
    single = run_batched(model, jobs, settings, seed=5, batch=1)
    assert sorted(done) == [0, 1, 2] and len(batched) == 3
    for job, got, one in zip(jobs, batched, single, strict=True):
        ref = run_offline(
            model, job.tracker_pos, job.tracker_quat, job.scene, seed=5, stride=stride
        )
        assert got.joints.shape == ref.joints.shape == (len(job.tracker_pos), 22, 3)
        # One lane at a time is the very same computation as run_offline: bit-identical.
        assert np.array_equal(one.joints, ref.joints) and np.array_equal(one.rot6d, ref.rot6d)
        assert np.abs(got.joints - ref.joints).max() < ROUNDING_JOINTS_M
        assert np.abs(got.local_rot - ref.local_rot).max() < ROUNDING_ROT
        assert got.seams == ref.seams == one.seams


def test_one_batched_window_is_rounding_close() -> None:
    torch.manual_seed(0)
    model = S2Fusion(tiny()).eval()
    feats, pts = torch.randn(2, 16, 54), torch.randn(2, 128, 3)

    def gen(seed: int) -> torch.Generator:
        return torch.Generator().manual_seed(seed)

    both = model.sample(feats, pts, generator=[gen(1), gen(2)])
    alone = model.sample(feats[1:], pts[1:], generator=[gen(2)])
    assert (both[1] - alone[0]).abs().max() < 1e-5


def test_baseline_batched_equals_unbatched(clips: list[GroundTruth]) -> None:
    torch.manual_seed(1)
    model = Baseline(tiny()).eval()
    jobs = _jobs(clips, with_scene=False)
    batched = run_batched(model, jobs, seed=0, batch=3)
    for job, got in zip(jobs, batched, strict=True):
        ref = run_offline(model, job.tracker_pos, job.tracker_quat, None, seed=0)
        assert np.abs(got.joints - ref.joints).max() < 1e-5  # no noise: one pass per window


def test_overrides_reach_the_model() -> None:
    model = S2Fusion(tiny())
    over = parse_overrides(
        [
            "use_prior=false",
            "guidance.phase=off",
            "diffusion.steps=2",
            "stride=8",
            "scene.floor_anchor=off",
            "prior.temperature=0.5",
        ]
    )
    used = apply(model, InferenceSettings(overrides=over))
    assert model.cfg.use_prior is False and model.cfg.guidance.phase is False
    assert model.cfg.scene.floor_anchor is False and model.cfg.prior.temperature == 0.5
    assert used["scene.floor_anchor"] is False and used["prior.temperature"] == 0.5
    assert model.cfg.guidance.penetration is True  # untouched
    assert model.cfg.stride == 8 and model.cfg.diffusion.steps == 2
    assert model.diffusion.cfg.steps == 2  # the Diffusion's own copy follows
    assert used["stride"] == 8 and used["steps"] == 2 and used["use_prior"] is False
    shorthand = apply(model, InferenceSettings(stride=3, steps=1, guidance=False))
    assert shorthand["stride"] == 3 and shorthand["steps"] == 1
    assert shorthand["guidance.penetration"] is False


def test_overrides_change_the_output(clips: list[GroundTruth]) -> None:
    """use_prior=false really runs another sampler path (plain diffusion from noise)."""
    torch.manual_seed(0)
    job = _jobs(clips[1:2], with_scene=True)
    base = run_batched(S2Fusion(tiny()).eval(), job, seed=0)[0]
    torch.manual_seed(0)
    model = S2Fusion(tiny()).eval()
    apply(model, InferenceSettings(overrides={"use_prior": False}))
    other = run_batched(model, job, seed=0)[0]
    assert np.abs(base.joints - other.joints).max() > 1e-2
    reseeded = run_batched(model, job, seed=1)[0]  # the scale the rounding bounds compare to
    assert np.abs(reseeded.local_rot - other.local_rot).max() > 100 * ROUNDING_ROT


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("window=8", "use_prior, guidance.penetration"),
        ("use_prior", "KEY=VALUE"),
        ("stride=abc", "needs an integer"),
        ("use_prior=maybe", "true/false"),
        ("prior.temperature=warm", "needs a number"),
    ],
)
def test_bad_overrides_are_refused(item: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_overrides([item])


def test_out_of_range_override_names_the_field() -> None:
    model = S2Fusion(tiny())
    with pytest.raises(ValueError, match="stride"):
        apply(model, InferenceSettings(overrides={"stride": 99}))
    assert set(OVERRIDE_KEYS) == {
        "use_prior", "guidance.penetration", "guidance.phase", "diffusion.steps", "stride",
        "scene.floor_anchor", "prior.temperature", "align_hands", "align_feet",
    }  # fmt: skip
    assert dataclasses.is_dataclass(model.cfg)
    assert ", ".join(OVERRIDE_KEYS) == cli_evaluate.SET_KEYS  # the CLI's help lists them all
