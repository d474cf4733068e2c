"""bench/tracking_loss.py's pure parts: conditions, pairing helpers, excess steps and head lag."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.latency_inputs import Truth
from bench.latency_level import FrameLog
from bench.tracking_loss import (
    NS,
    all_conditions,
    excess_steps,
    frame_device_ns,
    head_lag_ms,
    markdown_table,
    match_frames,
    nearest_index,
    parse_conditions,
    sample_tracks,
    score,
    spans,
)
from drivers.assembler import AssembledFrame, RoleFlag
from drivers.base import TRACKED_ROLES, Role, TrackerSample
from replay.convert import Burst
from replay.reader import Recording

FPS = 30


def test_the_conditions_are_the_issue_rows() -> None:
    names = [c.name for c in all_conditions()]
    bursts = [f"{r}-burst-{w}" for r in ("head", "left_hand", "right_hand") for w in (0.2, 0.5, 1)]
    assert names == [
        "clean",
        "dropout-0.1",
        "dropout-0.3",
        *bursts,
        "noise-1cm-2deg",
        "jitter-10ms",
    ]
    opts = {c.name: c.options(seed=1) for c in all_conditions()}
    assert opts["clean"].seed == 1 and opts["clean"].bursts == () and opts["clean"].dropout == 0
    assert opts["head-burst-0.5"].bursts == (Burst(Role.HEAD, 0.5, 2.0, 1.0),)
    assert opts["right_hand-burst-1"].bursts == (Burst(Role.RIGHT_HAND, 1.0, 2.0, 1.0),)
    noise = opts["noise-1cm-2deg"]
    assert (noise.position_noise_m, noise.rotation_noise_deg) == (0.01, 2.0)
    assert opts["jitter-10ms"].jitter_ms == 10 and opts["dropout-0.3"].dropout == 0.3


def test_condition_subsets_keep_table_order_and_unknown_names_are_refused() -> None:
    picked = parse_conditions("head-burst-0.5, clean,clean")
    assert [c.name for c in picked] == ["clean", "head-burst-0.5"]
    assert len(parse_conditions("all")) == len(all_conditions())
    with pytest.raises(ValueError, match=r"unknown conditions \['head-burst-0.3'\]; known: all"):
        parse_conditions("clean,head-burst-0.3")
    with pytest.raises(ValueError, match="unknown conditions"):
        parse_conditions(" , ")


def test_excess_steps_over_consecutive_frames_and_across_gaps() -> None:
    t = np.arange(10) / FPS
    truth = np.zeros((10, 22, 3))
    truth[:, :, 0] = 1.2 * t[:, None]  # walking at 1.2 m/s: a 40 mm step per frame
    k = np.arange(10)
    assert excess_steps(k, truth.copy(), truth) == (0.0, None)  # following the truth: no excess
    pub = truth.copy()
    pub[6:, 21, 0] += 0.3  # the right wrist jumps 0.3 m once, then moves on with the truth
    step, gaps = excess_steps(k, pub, truth)
    assert step == pytest.approx(300.0, abs=0.1) and gaps is None
    frozen = truth.copy()
    frozen[3:7] = truth[3]  # held still for three frames: smaller steps, never an excess
    frozen[7:] = truth[7:]
    step, _ = excess_steps(k, frozen, truth)
    assert step == pytest.approx(4 * 40.0 - 40.0, abs=0.1)  # the catch-up step after the hold
    gapped = np.r_[0:3, 6:10]  # frames 3..5 never published: that pair is a gap, not a step
    step, gaps = excess_steps(gapped, pub[gapped], truth[gapped])
    assert step == pytest.approx(0.0, abs=1e-6) and gaps == pytest.approx(300.0, abs=0.1)
    assert excess_steps(k[:1], pub[:1], truth[:1]) == (None, None)


@pytest.mark.parametrize("delay_ms", [0.0, 40.0, -25.0, 101.3])
def test_head_lag_is_the_shift_that_best_aligns_the_heads(delay_ms: float) -> None:
    truth_t = np.arange(0, 6 * NS, NS // FPS, dtype=np.int64)
    path = np.stack(
        [np.sin(2.1 * truth_t / NS), 1.6 + 0.05 * np.cos(5 * truth_t / NS), 0.7 * truth_t / NS],
        axis=-1,
    )
    shown = truth_t + 7_000_000  # published moments off the truth's own frames
    head = np.stack([np.interp(shown - delay_ms * 1e6, truth_t, path[:, d]) for d in range(3)], -1)
    lag = head_lag_ms(shown.astype(np.float64), head, truth_t.astype(np.float64), path)
    assert lag == pytest.approx(delay_ms, abs=0.3)
    assert head_lag_ms(shown[:5].astype(np.float64), head[:5], truth_t, path) is None


def _frame(k: int, t_capture: int, t_assembled: int, flags: tuple[int, ...]) -> AssembledFrame:
    n = len(TRACKED_ROLES)
    return AssembledFrame(
        k,
        k * NS // FPS,
        t_capture,
        t_assembled,
        TRACKED_ROLES,
        np.zeros((n, 3)),
        np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        np.array(flags, dtype=np.uint8),
    )


def test_published_frames_find_their_assembled_frames_in_order() -> None:
    frames = [_frame(k, 100 + k, 200 + k, (0, 0, 0)) for k in range(6)]
    frames[3] = _frame(3, 0, 203, (2, 2, 2))  # invalid: never published
    published = [(100, 200), (101, 201), (104, 204), (105, 205), (999, 999)]
    assert match_frames(published, frames).tolist() == [0, 1, 4, 5, -1]


def test_a_grid_frame_shows_the_device_time_its_ok_roles_were_interpolated_at() -> None:
    samples = []
    for i in range(40):
        dev_us = 1_000_000 + i * 11_111
        for r, role in enumerate(TRACKED_ROLES):
            late = 5_000_000 + r * 1_000 + (3_000_000 if i % 4 else 0)  # least delay 5 ms + r µs
            if i < 2:
                late += 20_000_000  # the first two arrive late: the offset starts too high
            pose = (np.zeros(3), np.array([0, 0, 0, 1.0]))
            samples.append(TrackerSample(role, dev_us * 1000 + late, *pose, t_device_us=dev_us))
    tracks = sample_tracks(samples)
    head = tracks[Role.HEAD]
    assert np.all(np.diff(head.host_ns) > 0)
    assert int(head.host_ns[-1] - head.device_ns[-1]) == 5_000_000
    assert int(tracks[Role.RIGHT_HAND].host_ns[-1] - tracks[Role.RIGHT_HAND].device_ns[-1]) == (
        5_002_000
    )
    g = 1_300_000_000  # device 1.2950 s for the head, 1.294 998 s for the left hand, …
    ok = _frame(39, 0, 0, (0, 0, 0))
    ok = AssembledFrame(39, g, 0, 0, ok.roles, ok.positions, ok.orientations, ok.flags)
    assert frame_device_ns(ok, tracks) == pytest.approx(g - 5_001_000)
    held = AssembledFrame(
        39,
        g,
        0,
        0,
        ok.roles,
        ok.positions,
        ok.orientations,
        np.array([RoleFlag.HELD, 0, 0], dtype=np.uint8),
    )
    assert frame_device_ns(held, tracks) == pytest.approx(g - 5_001_500)  # the head left out
    # Early on, the late first samples were placed 20 ms later: so is what a frame there shows.
    early = AssembledFrame(
        0, 1_025_000_000, 0, 0, ok.roles, ok.positions, ok.orientations, ok.flags
    )
    assert frame_device_ns(early, tracks) < 1_025_000_000 - 5_001_000 - 10_000_000


def test_nearest_index_spans_and_the_table() -> None:
    t = np.array([0, 10, 20, 30])
    assert nearest_index(t, np.array([-3, 4, 6, 15, 29, 40])).tolist() == [0, 0, 1, 1, 3, 3]
    missed = np.r_[np.arange(30, 45), [60], np.arange(90, 93)] / FPS
    assert spans(missed, 1 / FPS) == [[1.0, 1.467], [2.0, 2.0], [3.0, 3.067]]
    assert spans(np.zeros(0), 1 / FPS) == []
    row = {
        "condition": "clean",
        "mpjpe_mm": 33.46,
        "lower_pe_mm": 64.0,
        "published_share": 0.98,
        "max_excess_step_mm": None,
        "lag_ms": 0.4,
        "capture_to_publish_p50_ms": 21.0,
    }
    table = markdown_table([row]).splitlines()
    assert table[0].startswith("| condition | MPJPE (mm) |") and len(table) == 3
    assert table[2] == "| clean | 33.5 | 64.0 | 98.0 % | – | 0.4 | 21.0 |"


def test_score_pairs_published_frames_with_the_moments_they_show(tmp_path: Path) -> None:
    """A perfect model behind a 5 ms receive delay: no error, two frames never published, one
    frame 0.2 m off."""
    gt_ns = 1_000_000_000 + np.arange(90) * NS // FPS  # 3 s of ground truth, device clock
    path = np.zeros((90, 22, 3))
    path[..., 0] = (gt_ns[:, None] - gt_ns[0]) / NS  # every joint walks at 1 m/s along x
    truth = Truth(gt_ns, path, pose_offset_ns=0)
    samples = [
        TrackerSample(
            role,
            dev_us * 1000 + 5_000_000,
            np.zeros(3),
            np.array([0, 0, 0, 1.0]),
            t_device_us=dev_us,
        )
        for dev_us in 1_000_000 + np.arange(271) * 100_000 // 9
        for role in TRACKED_ROLES
    ]
    ks = [k for k in range(30, 140) if 1_005_000_000 < k * NS // FPS < 3_900_000_000]
    frames = [_frame(k, k * NS // FPS + 7, k * NS // FPS + 9, (0, 0, 0)) for k in ks]
    log = FrameLog()
    for f in frames:
        if f.index in (ks[10], ks[11]):
            continue  # never published
        shown = f.t_grid_ns - 5_000_000
        joints, _ = truth.joints_at(np.array([shown]))
        if f.index == ks[20]:
            joints = joints + np.array([0.2, 0.0, 0.0])
        log.rows.append(
            (
                len(log.rows),
                f.t_capture_ns,
                f.t_assembled_ns,
                0,
                0,
                f.t_capture_ns + 30_000_000,
                0,
                0,
                1,
            )
        )
        log.joints.append(joints[0])
    log.rows.insert(5, (99, 1, 2, 0, 0, 0, 0, 0, 1))  # one without an assembled frame
    log.joints.insert(5, np.zeros((22, 3)))
    rec = Recording(tmp_path / "none.mcap", None, {}, inputs=list(samples), frames=frames)
    s = score("synthetic", log, rec, truth)
    d = s.describe()
    assert d["frames_unpaired"] == 1 and d["frames_outside_truth"] == 0
    assert s.frames == len(ks) - 2 and s.hit == len(ks) - 2 and s.gt_frames == 90
    assert d["mpjpe_mm"] == pytest.approx(200 / len(ks), abs=0.5)  # the one frame 0.2 m off
    assert d["max_excess_step_consecutive_mm"] == pytest.approx(200, abs=0.1)
    assert d["max_excess_step_across_gaps_mm"] == pytest.approx(0, abs=0.1)
    assert d["gaps_between_published_frames"] == 1
    # The ground-truth frames nearest the two unpublished moments, beside the clip's first frame
    # (before the first grid point) and its last three (after the last one).
    missed = [round((k * NS // FPS - 5_000_000 - gt_ns[0]) * FPS / NS) / FPS for k in ks[10:12]]
    assert d["unpublished_spans_s"] == [[0.0, 0.0], [round(m, 3) for m in missed], [2.9, 2.967]]
    assert d["lag_ms"] == pytest.approx(0.0, abs=0.3)
    assert d["capture_to_publish_p50_ms"] == pytest.approx(30.0)
