"""Reader: complete files, files cut at any byte, corrupted chunks, files that are not MCAP."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from replay_streams import session_stream

from drivers.base import TrackerSample
from replay.reader import RecordingReader, iter_inputs, read_recording
from replay.recorder import Recorder
from replay.schemas import SessionMeta


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[TrackerSample]]:
    path = tmp_path_factory.mktemp("rec") / "r.mcap"
    samples = [x for x in session_stream(1.0) if isinstance(x, TrackerSample)]
    with Recorder(path, SessionMeta("t"), chunk_size=2048, foxglove=False) as rec:
        for s in samples:
            rec.write_sample(s)
    return path, samples


@given(frac=st.floats(0.0, 1.0))
def test_a_file_cut_anywhere_yields_a_prefix(recording, tmp_path_factory, frac: float) -> None:
    path, samples = recording
    data = path.read_bytes()
    cut = tmp_path_factory.mktemp("cut") / "c.mcap"
    cut.write_bytes(data[: max(8, int(len(data) * frac))])
    rec = read_recording(cut)
    got = [s.t_host_ns for s in rec.samples]
    assert got == [s.t_host_ns for s in samples[: len(got)]]
    if frac < 1.0:
        assert not rec.complete and rec.error is not None
    if frac > 0.9:  # the chunks before the last one are intact
        assert len(got) > len(samples) // 2


def test_complete_file_reads_everything(recording) -> None:
    path, samples = recording
    reader = RecordingReader(path)
    msgs = list(reader)
    assert reader.complete and len(msgs) == len(samples) == reader.messages
    assert [m.sequence for m in msgs] == list(range(len(samples)))
    assert len(list(iter_inputs(path))) == len(samples)


def test_corrupt_chunk_stops_at_the_crc_error(recording, tmp_path: Path) -> None:
    path, samples = recording
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rec = read_recording(bad)
    assert not rec.complete and rec.error is not None
    assert 0 < len(rec.samples) < len(samples)


def test_not_an_mcap_file_is_a_clear_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not a recording at all")
    with pytest.raises(ValueError, match=r"junk\.mcap.*not an MCAP"):
        read_recording(junk)
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(b"\x89MC")
    with pytest.raises(ValueError, match=r"tiny\.mcap"):
        read_recording(tiny)
    with pytest.raises(FileNotFoundError, match=r"missing\.mcap"):
        read_recording(tmp_path / "missing.mcap")
