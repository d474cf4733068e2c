"""Converter: mocap → tracker recording (bundled CMU 02_01 walk)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from drivers.assembler import FrameAssembler
from drivers.base import TRACKED_ROLES
from drivers.calibration import Calibration
from model import rotations_np as rot
from model.data.clip import SmplClip
from model.data.readers import read_mocap
from model.data.retarget import retarget
from replay.convert import ConvertOptions, device_count, device_samples, write_recording
from replay.reader import iter_inputs, read_recording

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "cmu"


@pytest.fixture(scope="module")
def clip() -> SmplClip:
    return retarget(read_mocap(ASSETS / "02_01.amc.gz", asf=ASSETS / "02.asf"))


def test_clean_conversion_reproduces_the_tracker_poses(clip: SmplClip) -> None:
    samples = device_samples(clip, ConvertOptions(rate_hz=90))
    n = device_count(clip, 90)
    assert n == 3 * (clip.num_frames - 1) + 1 and len(samples) == 3 * n
    pos30, quat30 = clip.tracker_poses()
    for r, role in enumerate(TRACKED_ROLES):
        mine = [s for s in samples if s.role == role]
        # Every third 90 Hz tick lands on a 30 Hz frame: exactly the clip's tracker pose there.
        np.testing.assert_allclose([s.position for s in mine[::3]], pos30[:, r], atol=1e-12)
        np.testing.assert_allclose(
            np.abs(np.sum([s.orientation for s in mine[::3]] * quat30[:, r], axis=1)),
            1.0,
            atol=1e-9,
        )
        assert [s.seq for s in mine] == [k % 256 for k in range(n)]
        steps = {b.t_device_us - a.t_device_us for a, b in itertools.pairwise(mine)}  # type: ignore[operator]
        assert steps <= {11_111, 11_112}
    hosts = [s.t_host_ns for s in samples]
    assert hosts == sorted(hosts)


def test_noise_jitter_dropouts_are_seeded_and_sized(clip: SmplClip) -> None:
    opts = ConvertOptions(
        rate_hz=250,
        position_noise_m=0.01,
        rotation_noise_deg=2.0,
        jitter_ms=4.0,
        dropout=0.1,
        seed=3,
    )
    a, b = device_samples(clip, opts), device_samples(clip, opts)
    assert len(a) == len(b) and all(
        x.t_host_ns == y.t_host_ns and np.array_equal(x.position, y.position)
        for x, y in zip(a, b, strict=True)
    )
    clean = {(s.role, s.t_device_us): s for s in device_samples(clip, ConvertOptions(rate_hz=250))}
    n = 3 * device_count(clip, 250)
    assert abs(len(a) / n - 0.9) < 0.03
    err = np.array([s.position - clean[(s.role, s.t_device_us)].position for s in a])
    assert abs(float(err.std()) - 0.01) < 0.001
    ang = [
        rot.geodesic_angle(
            rot.quat_to_matrix(s.orientation),
            rot.quat_to_matrix(clean[(s.role, s.t_device_us)].orientation),
        )
        for s in a[:300]
    ]
    # The angle of a 3-D Gaussian rotation vector with σ per axis has mean σ·√(8/π).
    assert abs(np.degrees(np.mean(ang)) - 2.0 * np.sqrt(8 / np.pi)) < 0.4
    late = np.array([s.t_host_ns - 10**10 - (s.t_device_us - 10**6) * 1000 - 2 * 10**6 for s in a])  # type: ignore[operator]
    assert late.min() >= 0 and np.median(late) < 4e6
    other = device_samples(clip, ConvertOptions(**{**opts.__dict__, "seed": 4}))
    assert [s.t_host_ns for s in other] != [s.t_host_ns for s in a]


def test_recording_has_samples_frames_truth_and_identity_calibration(
    clip: SmplClip, tmp_path: Path
) -> None:
    out = tmp_path / "walk.mcap"
    res = write_recording(
        clip,
        out,
        ConvertOptions(jitter_ms=2.0, dropout=0.02, seed=1),
        source="02_01.amc.gz",
        version="t",
    )
    rec = read_recording(out)
    assert rec.complete and len(rec.samples) == res.samples and len(rec.frames) == res.frames
    assert res.frames >= 80 and res.samples + res.dropped == 3 * device_count(clip, 90)
    assert rec.session is not None and rec.session.calibration == Calibration.identity().to_json()
    assert rec.session.source_url == "mocap:02_01.amc.gz"
    assert len(rec.ground_truth) == clip.num_frames
    np.testing.assert_array_equal(rec.ground_truth[7].rotations, clip.local_quat[7])
    np.testing.assert_array_equal(rec.ground_truth[7].root_translation, clip.root_translation[7])
    # The recorded frames are what re-assembling the recorded samples gives, bit for bit.
    asm, again = FrameAssembler(), []
    for item in iter_inputs(out):
        again += asm.feed(item)
    assert len(again) == len(rec.frames)
    assert all(
        x.positions.tobytes() == y.positions.tobytes() and x.index == y.index
        for x, y in zip(again, rec.frames, strict=True)
    )
    # Tracker frames follow the truth: the head frame at grid time g is near the clip's head there.
    _, joints = clip.fk()
    f = rec.frames[40]
    k = (f.t_grid_ns - 10**10 - 2 * 10**6) * clip.fps / 1e9
    assert np.linalg.norm(f.positions[0] - joints[round(k), 15]) < 0.05


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"rate_hz": 0}, "1..2000"), ({"dropout": 1.0}, "dropout"), ({"jitter_ms": -1}, "jitter")],
)
def test_bad_options(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ConvertOptions(**kwargs)


def test_shipped_demo_matches_its_documented_command(clip: SmplClip, tmp_path: Path) -> None:
    demo = ASSETS.parent / "demo.mcap"
    opts = ConvertOptions(
        rate_hz=90,
        position_noise_m=0.002,
        rotation_noise_deg=0.5,
        jitter_ms=2,
        dropout=0.01,
        seed=0,
    )
    fresh = tmp_path / "demo.mcap"
    write_recording(clip, fresh, opts, source="02_01.amc.gz", version="t")
    shipped, made = read_recording(demo), read_recording(fresh)
    assert shipped.complete and shipped.session is not None
    assert shipped.session.config["converter"] == made.session.config["converter"]  # type: ignore[union-attr]
    assert len(shipped.samples) == len(made.samples) > 700
    assert all(
        a.t_host_ns == b.t_host_ns and np.array_equal(a.position, b.position)
        for a, b in zip(shipped.samples, made.samples, strict=True)
    )
    assert len(shipped.frames) == len(made.frames) and len(shipped.ground_truth) == 86
