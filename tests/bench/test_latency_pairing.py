"""bench/latency.py's pairing of published frames with moments of their input, and its accuracy
figures: the grid from t_capture, the server's clock offset from a probe recording (frames made by
the real FrameAssembler), passes of a looped replay, the demo cut at an offset, MPJPE and the
reference distance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.latency_inputs import DEMO, load_truth, write_rotated
from bench.latency_pairing import NS, Passes, device_time_at, grid_index, grid_time, read_probe
from bench.latency_report import Paired, accuracy
from drivers.assembler import FrameAssembler
from drivers.base import TRACKED_ROLES, TrackerSample
from replay import schemas as sc
from replay.passes import PASS_GAP_NS
from replay.reader import read_recording
from replay.recorder import Recorder

FPS = 30


def test_grid_index_is_the_last_grid_time_before_capture_and_walks_late_frames_back() -> None:
    k_true = np.arange(1000, 1010)
    g = grid_time(k_true, FPS)
    delay = np.full(len(g), 4_000_000)
    delay[3] = 45_000_000  # received past the next grid point
    k = grid_index(g + delay, FPS)
    np.testing.assert_array_equal(k, k_true)
    without_cap = (g + delay) * FPS // NS
    assert without_cap[3] == 1004  # what the cap corrects


def _probe_recording(path: Path, start_ns: int, delays_ns: np.ndarray) -> tuple[int, list]:
    """One second of three trackers at 90 Hz received `delays_ns` late, assembled by the real
    assembler, each frame published as a pose: a probe as the server records it."""
    dev0_us = 7_000_000
    asm = FrameAssembler()
    frames = []
    with Recorder(path, sc.SessionMeta(software_version="t", source_url="t")) as rec:
        for i in range(90):
            for r, role in enumerate(TRACKED_ROLES):
                dev_us = dev0_us + round(i * 1e6 / 90)
                delay = int(delays_ns[(3 * i + r) % len(delays_ns)])
                t = start_ns + (dev_us - dev0_us) * 1000 + delay
                pos, quat = np.array([0.1 * r, 1.5, 0.0]), np.array([0, 0, 0, 1.0])
                s = TrackerSample(
                    role, t, pos, quat, t_device_us=dev_us, seq=i % 256, device_id="t"
                )
                rec.write_sample(s)
                for f in asm.push(s):
                    rec.write_frame(f)
                    frames.append(f)
        rest = np.tile([0, 0, 0, 1.0], (22, 1))
        for n, f in enumerate(frames):
            if f.valid:
                rec.write_pose(
                    sc.PoseRecord(
                        n, f.t_capture_ns, f.t_capture_ns, np.zeros(3), rest, np.zeros((22, 3))
                    )
                )
    return start_ns - dev0_us * 1000, [f for f in frames if f.valid]


def test_probe_offset_and_grid_match_the_real_assembler(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    delays = rng.uniform(0, 3e6, 270).astype(np.int64)
    delays[::50] = 0  # some samples arrive at once: the least delay sets the offset
    offset, frames = _probe_recording(tmp_path / "p.mcap", 50 * NS + 12_345_678, delays)
    probe = read_probe(tmp_path / "p.mcap", FPS)
    assert set(probe.offsets_ns.values()) == {offset}
    assert probe.grid_checked == len(frames) > 20 and probe.grid_wrong == 0
    g = np.array([f.t_grid_ns for f in frames])
    # The frame at grid time g shows device time g - offset: where the assembler put the samples.
    np.testing.assert_allclose(device_time_at(g, probe), g - offset)


def test_a_probe_with_late_receipts_reports_its_offset_moving(tmp_path: Path) -> None:
    delays = np.r_[np.zeros(135), np.full(135, 40e6)].astype(np.int64)  # second half 40 ms late
    _probe_recording(tmp_path / "p.mcap", 50 * NS, delays)
    assert read_probe(tmp_path / "p.mcap", FPS).halves_disagree_ms == pytest.approx(40.0, abs=0.01)


def test_passes_locate_device_times_in_the_recording() -> None:
    passes = Passes.of(DEMO)
    span = passes.last_device_ns - passes.first_device_ns
    inside = passes.first_device_ns + span // 2
    shift = int(passes.device_shift_ns(np.array([3]))[0])
    p, own, ok = passes.locate(
        np.array([inside, inside + shift, passes.last_device_ns + 10_000_000])
    )
    np.testing.assert_array_equal(p, [0, 3, 0])
    np.testing.assert_allclose(own[:2], [inside, inside])
    assert ok.tolist() == [True, True, False]  # the last one is in the gap before pass 1
    assert passes.pass_ns > span + PASS_GAP_NS - 50_000_000  # host span ≈ device span


def test_a_cut_copy_keeps_its_truth_with_its_samples(tmp_path: Path) -> None:
    write_rotated(DEMO, tmp_path / "cut.mcap", 0.5)
    rec = read_recording(tmp_path / "cut.mcap")
    truth = load_truth(tmp_path / "cut.mcap")
    assert truth is not None
    heads = [s for s in rec.inputs if isinstance(s, TrackerSample) and s.role == TRACKED_ROLES[0]]
    dev = np.array([s.t_device_us for s in heads], dtype=np.int64)
    assert np.all(np.diff(dev) > 0)  # device time still grows: no re-anchor in the replay
    first = read_recording(DEMO).inputs[0]
    assert isinstance(first, TrackerSample) and heads[0].t_device_us != first.t_device_us
    joints, inside = truth.joints_at(dev * 1000 + truth.pose_offset_ns)
    pos = np.array([s.position for s in heads])
    err = np.linalg.norm(joints[:, 15] - pos, axis=-1)[inside]  # joint 15: the head
    assert inside.mean() > 0.9 and np.median(err) < 0.01  # the recording's own 2 mm noise
    wrong = truth.joints_at(dev * 1000 + truth.pose_offset_ns + 300_000_000)[0][:, 15]
    assert np.median(np.linalg.norm(wrong - pos, axis=-1)[inside]) > 0.05


def test_accuracy_against_truth_and_reference() -> None:
    truth = load_truth(DEMO)
    assert truth is not None
    own = np.arange(1_100_000_000, 3_500_000_000, 33_333_333)  # device ns inside the recording
    pose = own + truth.pose_offset_ns
    exact, _ = truth.joints_at(pose)
    off = exact + np.array([0.0, 0.01, 0.0])  # every joint 10 mm up
    zeros = np.zeros(len(own), dtype=np.int64)
    stream = Paired("demo", 0, zeros, own.astype(float), off, truth, pose)
    later, _ = truth.joints_at(pose + 5_000_000)  # a reference whose frames fall 5 ms later
    ref = Paired("demo", 0, zeros, own + 5e6, later, truth, pose + 5e6)
    acc = accuracy([stream], {"demo": ref}, FPS)
    assert acc["mpjpe_mm"] == pytest.approx(10.0, abs=0.01)
    assert acc["to_reference_mm"] == pytest.approx(10.0, abs=1.0)  # the reference, interpolated
    assert acc["reference_mpjpe_mm"] < 1.0 and acc["delta_mpjpe_pct"] > 1000
    alone = accuracy([stream], {}, FPS)
    assert alone["to_reference_mm"] is None and alone["frames_with_reference"] == 0
