"""Batched evaluation (`model.eval_batch`): lockstep batches equal the per-clip sampler runs;
inference overrides are applied to the model and bad keys are refused."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from model.baseline import Baseline
from model.config import SamplerConfig, parse_pairs, setting_keys, tiny
from model.diffusion import Diffusion
from model.eval_batch import ClipJob, InferenceSettings, apply, run_batched
from model.evaluate import GroundTruth, clip_scene, load_ground_truth
from model.s2fusion import S2Fusion
from model.sampler import run_offline
from service.cli import evaluate as cli_evaluate
from tests.model.model_helpers import one_thread  # noqa: F401

CLIP = Path(__file__).resolve().parents[2] / "assets" / "cmu" / "02_01.amc.gz"
TINY = tiny()


def _s2fusion() -> S2Fusion:
    return S2Fusion(TINY.model, TINY.sampler)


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
    model = _s2fusion().eval()  # guidance on: penetration and phase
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
    model = _s2fusion().eval()
    feats, pts = torch.randn(2, 16, 54), torch.randn(2, 128, 3)

    def gen(seed: int) -> torch.Generator:
        return torch.Generator().manual_seed(seed)

    both = model.sample(feats, pts, generator=[gen(1), gen(2)])
    alone = model.sample(feats[1:], pts[1:], generator=[gen(2)])
    assert (both[1] - alone[0]).abs().max() < 1e-5


def test_baseline_batched_equals_unbatched(clips: list[GroundTruth]) -> None:
    torch.manual_seed(1)
    model = Baseline(TINY.model, TINY.sampler).eval()
    jobs = _jobs(clips, with_scene=False)
    batched = run_batched(model, jobs, seed=0, batch=3)
    for job, got in zip(jobs, batched, strict=True):
        ref = run_offline(model, job.tracker_pos, job.tracker_quat, None, seed=0)
        assert np.abs(got.joints - ref.joints).max() < 1e-5  # no noise: one pass per window


def test_overrides_reach_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    model = _s2fusion()
    over = parse_pairs(
        [
            "use_prior=false",
            "guidance.phase=off",
            "steps=2",
            "stride=8",
            "floor_anchor=off",
            "temperature=0.5",
        ]
    )
    used = apply(model, InferenceSettings(overrides=over))
    sp = model.sampling
    assert sp.use_prior is False and sp.guidance.phase is False
    assert sp.floor_anchor is False and sp.temperature == 0.5
    assert used["floor_anchor"] is False and used["temperature"] == 0.5
    assert sp.guidance.penetration is True  # untouched
    assert sp.stride == 8 and sp.steps == 2
    assert model.cfg == TINY.model  # the architecture is not an inference setting
    # The model samples with its own settings: its diffusion runs the 2 steps.
    steps: list[int] = []
    real = Diffusion.sample

    def spy(self: Diffusion, *args: Any, **kwargs: Any) -> torch.Tensor:
        steps.append(kwargs["steps"])
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Diffusion, "sample", spy)
    model.eval().sample(torch.randn(1, 16, 54), torch.randn(1, 128, 3))
    assert steps == [2]
    assert used["stride"] == 8 and used["steps"] == 2 and used["use_prior"] is False
    # The report's flat settings: every sampler setting, the guidance switch, the overrides.
    flat = set(setting_keys(sp))
    assert set(used) == flat | {"guidance", "overrides"} and used["overrides"] == over
    shorthand = apply(model, InferenceSettings(stride=3, steps=1, guidance=False))
    assert shorthand["stride"] == 3 and shorthand["steps"] == 1
    assert shorthand["guidance.penetration"] is False


def test_overrides_change_the_output(clips: list[GroundTruth]) -> None:
    """use_prior=false really runs another sampler path (plain diffusion from noise)."""
    torch.manual_seed(0)
    job = _jobs(clips[1:2], with_scene=True)
    base = run_batched(_s2fusion().eval(), job, seed=0)[0]
    torch.manual_seed(0)
    model = _s2fusion().eval()
    apply(model, InferenceSettings(overrides={"use_prior": False}))
    other = run_batched(model, job, seed=0)[0]
    assert np.abs(base.joints - other.joints).max() > 1e-2
    reseeded = run_batched(model, job, seed=1)[0]  # the scale the rounding bounds compare to
    assert np.abs(reseeded.local_rot - other.local_rot).max() > 100 * ROUNDING_ROT


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("window=8", "no setting 'window' \\(settings here: stride, steps, t_start"),
        ("diffusion.steps=2", "no section 'diffusion'"),  # the keys from before the split
        ("use_prior", "KEY=VALUE"),
        ("stride=abc", "expected an integer"),
        ("use_prior=maybe", "expected a boolean"),
        ("temperature=warm", "expected a number"),
    ],
)
def test_bad_overrides_are_refused(item: str, message: str) -> None:
    model = _s2fusion()
    with pytest.raises(ValueError, match=message):
        apply(model, InferenceSettings(overrides=parse_pairs([item])))
    assert model.sampling == TINY.sampler


def test_out_of_range_override_names_the_field() -> None:
    model = _s2fusion()
    with pytest.raises(ValueError, match="stride"):
        apply(model, InferenceSettings(overrides={"stride": 99}))
    assert model.sampling == TINY.sampler  # refused before it was set
    # The settings an evaluation may change include the ones it always could (new names).
    keys = setting_keys(SamplerConfig())
    assert {
        "use_prior", "guidance.penetration", "guidance.phase", "steps", "stride",
        "floor_anchor", "temperature", "align_hands", "align_feet",
    } <= set(keys)  # fmt: skip
    assert dataclasses.is_dataclass(model.sampling)
    assert ", ".join(keys) == cli_evaluate.SET_KEYS  # the CLI's help lists them all
