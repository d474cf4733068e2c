"""Converter bursts: a tracker silent for WIDTH s every PERIOD s from START (bundled CMU walk)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.base import Role, TrackerSample
from model.data.clip import SmplClip
from model.data.readers import read_mocap
from model.data.retarget import retarget
from replay.convert import Burst, ConvertOptions, device_count, device_samples, write_recording
from replay.reader import read_recording

ASSETS = Path(__file__).resolve().parents[2] / "assets" / "cmu"
T0_US = ConvertOptions().t0_device_us


@pytest.fixture(scope="module")
def clip() -> SmplClip:
    return retarget(read_mocap(ASSETS / "02_01.amc.gz", asf=ASSETS / "02.asf"))


def _ticks(samples: list[TrackerSample], role: Role, rate_hz: int) -> set[int]:
    """The device ticks k (time k / rate) of one role's samples."""
    return {round((s.t_device_us - T0_US) * rate_hz / 1e6) for s in samples if s.role is role}  # type: ignore[operator]


def _by_tick(samples: list[TrackerSample], role: Role) -> dict[int | None, TrackerSample]:
    return {s.t_device_us: s for s in samples if s.role is role}


def test_silent_spans_are_exactly_where_specified(clip: SmplClip) -> None:
    n = device_count(clip, 90)
    assert n == 256  # 2.83 s at 90 Hz: ticks 0..255
    bursts = (Burst.parse("head:0.5@1+0.5"), Burst.parse("right:0.2@2"))
    samples = device_samples(clip, ConvertOptions(rate_hz=90, bursts=bursts))
    # At 90 Hz, [0.5, 1.0) s is ticks 45..89; every second from 0.5 s; the right hand is silent
    # over [1.0, 1.2) s, ticks 90..107 (the default start is 1 s; the next burst at 3 s is past).
    head_silent = set(range(45, 90)) | set(range(135, 180)) | set(range(225, 270))
    assert _ticks(samples, Role.HEAD, 90) == set(range(n)) - head_silent
    assert _ticks(samples, Role.RIGHT_HAND, 90) == set(range(n)) - set(range(90, 108))
    assert _ticks(samples, Role.LEFT_HAND, 90) == set(range(n))


def test_other_roles_and_the_random_draws_are_untouched(clip: SmplClip) -> None:
    base = ConvertOptions(rate_hz=90, position_noise_m=0.01, rotation_noise_deg=2, dropout=0.2)
    plain = device_samples(clip, base)
    burst = ConvertOptions(**{**base.__dict__, "bursts": (Burst.parse("left_hand:0.3@1+0.2"),)})
    silenced = device_samples(clip, burst)
    for role in (Role.HEAD, Role.RIGHT_HAND):
        a, b = _by_tick(plain, role), _by_tick(silenced, role)
        assert a.keys() == b.keys()
        for t, s in a.items():  # the same noise, dropouts and host times
            assert np.array_equal(s.position, b[t].position)
            assert np.array_equal(s.orientation, b[t].orientation)
            assert (s.seq, s.t_host_ns) == (b[t].seq, b[t].t_host_ns)
    # The silenced role keeps exactly its samples outside the bursts, unchanged.
    a, b = _by_tick(plain, Role.LEFT_HAND), _by_tick(silenced, Role.LEFT_HAND)
    clip_us = {t: t - T0_US for t in a if t is not None}
    outside = {t for t, c in clip_us.items() if c < 200_000 or (c - 200_000) % 10**6 >= 300_000}
    assert b.keys() == outside and len(outside) < len(a)
    assert all(np.array_equal(a[t].position, b[t].position) for t in b)


def test_recording_notes_the_bursts_and_counts_the_silenced(clip: SmplClip, tmp_path: Path) -> None:
    opts = ConvertOptions(bursts=(Burst.parse("head:0.5@2"),))
    res = write_recording(clip, tmp_path / "b.mcap", opts, source="02_01.amc.gz", version="t")
    rec = read_recording(tmp_path / "b.mcap")
    assert rec.session is not None
    assert rec.session.config["converter"]["bursts"] == ["head:0.5@2+1"]
    assert res.silenced == 45 and res.dropped == 45 and res.samples == 3 * 256 - 45
    # Without bursts the metadata has no such key, as recordings made before bursts existed.
    write_recording(clip, tmp_path / "c.mcap", ConvertOptions(), source="x", version="t")
    plain = read_recording(tmp_path / "c.mcap").session
    assert plain is not None and "bursts" not in plain.config["converter"]


@pytest.mark.parametrize(
    ("text", "burst"),
    [
        ("head:0.5@2", Burst(Role.HEAD, 0.5, 2.0, 1.0)),
        ("left:0.2@2+0", Burst(Role.LEFT_HAND, 0.2, 2.0, 0.0)),
        (" RIGHT_HAND : 1@2.5+1.25", Burst(Role.RIGHT_HAND, 1.0, 2.5, 1.25)),
        ("left_hand:0.1@0.3+3", Burst(Role.LEFT_HAND, 0.1, 0.3, 3.0)),
    ],
)
def test_burst_specs(text: str, burst: Burst) -> None:
    assert Burst.parse(text) == burst
    assert Burst.parse(burst.spec()) == burst


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("head:0.5", "expected ROLE:WIDTH@PERIOD"),
        ("head0.5@2", "expected ROLE:WIDTH@PERIOD"),
        ("head:0.5@2+", "expected ROLE:WIDTH@PERIOD"),
        ("pelvis:0.5@2", "unknown role 'pelvis'; accepted: head, left_hand, right_hand"),
        ("head:half@2", "are seconds"),
        ("head:0.5@2+1+2", "are seconds"),
        ("head:2@2", "below its period"),
        ("head:0@2", "width must be > 0"),
        ("head:-0.5@2", "width must be > 0"),
        ("head:0.5@2+-1", "start must be ≥ 0"),
        ("head:nan@2", "finite"),
        ("head:0.5@inf", "finite"),
    ],
)
def test_bad_burst_specs_are_refused(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        Burst.parse(text)
    assert repr(text) in str(err.value) and "\n" not in str(err.value)
