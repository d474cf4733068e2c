"""Wire-format unit and property tests: payload, COBS, CRC, frames, text lines, seq wrap."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.base import ErrorKind
from drivers.protocol import (
    POSE_PAYLOAD_SIZE,
    FrameDeframer,
    LineDeframer,
    PosePayload,
    ProtocolError,
    cobs_decode,
    cobs_encode,
    crc16_ccitt_false,
    decode_frame,
    encode_frame,
    encode_text,
    nmea_checksum,
    pack_pose,
    parse_text_line,
    seq_delta,
    seq_is_newer,
    unpack_pose,
)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
payloads = st.builds(
    PosePayload,
    device_time_us=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 255),
    sensor=st.integers(0, 255),
    flags=st.integers(0, 0xFFFF),
    position=st.tuples(f32, f32, f32),
    orientation=st.tuples(f32, f32, f32, f32),
    buttons=st.integers(0, 255),
)


def sample(seq: int = 7, t: int = 123_456) -> PosePayload:
    return PosePayload(t, seq, 1, 0x0003, (0.5, 1.5, -0.25), (0.0, 0.0, 0.0, 1.0), 0b101)


def test_payload_layout_is_37_bytes_little_endian() -> None:
    raw = pack_pose(sample())
    assert len(raw) == POSE_PAYLOAD_SIZE == 37
    assert raw[:4] == (123_456).to_bytes(4, "little")
    assert raw[4] == 7 and raw[5] == 1
    assert raw[6:8] == b"\x03\x00"
    assert struct.unpack("<f", raw[8:12])[0] == 0.5
    assert struct.unpack("<f", raw[32:36])[0] == 1.0  # w last
    assert raw[36] == 0b101


@given(payloads)
def test_payload_roundtrip(p: PosePayload) -> None:
    assert unpack_pose(pack_pose(p)) == p


@pytest.mark.parametrize("size", [0, 36, 38, 64])
def test_wrong_payload_size_is_length_error(size: int) -> None:
    with pytest.raises(ProtocolError) as err:
        unpack_pose(bytes(size))
    assert err.value.kind is ErrorKind.LENGTH


def test_crc16_ccitt_false_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [
        (b"", b"\x01"),
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    ],
)
def test_cobs_known_vectors(raw: bytes, encoded: bytes) -> None:
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


@given(st.binary(max_size=700))
def test_cobs_roundtrip_has_no_zero(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


def test_cobs_decode_rejects_overrun_and_zero() -> None:
    for bad in (b"\x05\x11", b"\x02\x00"):
        with pytest.raises(ProtocolError) as err:
            cobs_decode(bad)
        assert err.value.kind is ErrorKind.FRAMING


def test_frame_roundtrip_and_delimiters() -> None:
    payload = pack_pose(sample())
    frame = encode_frame(payload)
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    assert decode_frame(frame[1:-1]) == payload


def _with_crc(body: bytes, crc: int | None = None) -> bytes:
    crc = crc16_ccitt_false(body) if crc is None else crc
    return cobs_encode(body + crc.to_bytes(2, "little"))


def test_frame_faults_have_their_own_kinds() -> None:
    payload = pack_pose(sample())
    good_crc = crc16_ccitt_false(b"\x01\x01" + payload)
    cases = {
        ErrorKind.CRC: _with_crc(b"\x01\x01" + payload, good_crc ^ 0x0100),
        ErrorKind.LENGTH: _with_crc(b"\x01\x01" + payload[:-3]),
        ErrorKind.FRAMING: _with_crc(b"\x02\x01" + payload),  # wrong version
        ErrorKind.UNKNOWN_REPORT: _with_crc(b"\x01\x09" + payload),
    }
    for kind, encoded in cases.items():
        with pytest.raises(ProtocolError) as err:
            decode_frame(encoded)
        assert err.value.kind is kind, kind
    with pytest.raises(ProtocolError) as err:
        decode_frame(b"\x02\x01")
    assert err.value.kind is ErrorKind.FRAMING


def test_deframer_handles_split_chunks_and_garbage() -> None:
    frames = [encode_frame(pack_pose(sample(seq=i))) for i in range(5)]
    stream = b"\x13\x37garbage" + b"".join(frames)
    deframer = FrameDeframer()
    out: list[bytes | ProtocolError] = []
    for i in range(len(stream)):  # byte by byte: worst-case fragmentation
        out += deframer.feed(stream[i : i + 1])
    good = [unpack_pose(o).seq for o in out if isinstance(o, bytes)]
    faults = [o.kind for o in out if isinstance(o, ProtocolError)]
    assert good == [0, 1, 2, 3, 4]
    assert faults == [ErrorKind.FRAMING]  # the garbage run, then resync at the next 0x00


def test_deframer_overlong_run_is_one_framing_fault() -> None:
    deframer = FrameDeframer()
    out = deframer.feed(b"\xaa" * 500)
    out += deframer.feed(b"\xaa" * 500 + encode_frame(pack_pose(sample())))
    assert [type(o) for o in out] == [ProtocolError, bytes]


def test_text_line_matches_spec_example() -> None:
    line = encode_text(PosePayload(1000, 3, 2, 0, (0.0, 1.5, 0.25), (0.0, 0.0, 0.0, 1.0), 1))
    assert line.startswith(b"$POSE,2,3,1000,0,1.5,0.25,0,0,0,1,1*")
    assert line.endswith(b"\r\n")
    inner = line[1 : line.index(b"*")]
    assert int(line[line.index(b"*") + 1 : -2], 16) == nmea_checksum(inner)


text_payloads = st.builds(
    PosePayload,
    device_time_us=st.integers(0, 2**32 - 1),
    seq=st.integers(0, 255),
    sensor=st.integers(0, 255),
    flags=st.just(0),  # the text protocol carries no flags
    position=st.tuples(f32, f32, f32),
    orientation=st.tuples(f32, f32, f32, f32),
    buttons=st.integers(0, 255),
)


@given(text_payloads)
def test_text_roundtrip_is_exact_for_float32(p: PosePayload) -> None:
    assert parse_text_line(encode_text(p)) == p


def test_text_faults_have_their_own_kinds() -> None:
    good = encode_text(sample()).rstrip(b"\r\n")
    star = good.index(b"*")
    bad_sum = good[: star + 1] + b"%02X" % ((int(good[star + 1 :], 16) + 1) % 256)
    short_inner = b"POSE,1,2,3,0,0,0"
    short = b"$" + short_inner + b"*%02X" % nmea_checksum(short_inner)
    word_inner = b"POSE,1,x,3,0,0,0,0,0,0,1,0"
    word = b"$" + word_inner + b"*%02X" % nmea_checksum(word_inner)
    cases = {
        bad_sum: ErrorKind.CRC,
        short: ErrorKind.LENGTH,
        word: ErrorKind.FRAMING,
        b"POSE,1,2*00": ErrorKind.FRAMING,
        good[:star]: ErrorKind.FRAMING,
    }
    for line, kind in cases.items():
        with pytest.raises(ProtocolError) as err:
            parse_text_line(line)
        assert err.value.kind is kind, line


def test_text_out_of_float32_range_becomes_inf() -> None:
    inner = b"POSE,0,0,0,1e39,0,0,0,0,0,1,0"
    parsed = parse_text_line(b"$" + inner + b"*%02X" % nmea_checksum(inner))
    assert parsed.position[0] == math.inf and not parsed.is_finite()


def test_text_nan_parses_for_the_validator_to_reject() -> None:
    p = PosePayload(5, 1, 0, 0, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0)
    parsed = parse_text_line(encode_text(p))
    assert math.isnan(parsed.position[0]) and not parsed.is_finite()


def test_line_deframer_resyncs_after_garbage() -> None:
    lines = [encode_text(sample(seq=i)) for i in range(3)]
    stream = b"noise\x00\xff" + lines[0] + b"junk" + lines[1] + b"\n\r\n" + lines[2]
    deframer = LineDeframer()
    out: list[PosePayload | ProtocolError] = []
    for i in range(0, len(stream), 5):
        out += deframer.feed(stream[i : i + 5])
    assert [o.seq for o in out if isinstance(o, PosePayload)] == [0, 1, 2]
    assert [o.kind for o in out if isinstance(o, ProtocolError)] == [ErrorKind.FRAMING] * 2


def test_seq_wraparound() -> None:
    assert seq_delta(0, 255) == 1
    assert seq_delta(255, 0) == -1
    assert seq_delta(5, 5) == 0
    assert seq_is_newer(2, 250) and not seq_is_newer(250, 2)
    assert not seq_is_newer(9, 9)


@given(st.integers(0, 255), st.integers(-128, 127))
def test_seq_delta_inverts_addition(old: int, step: int) -> None:
    assert seq_delta((old + step) % 256, old) == step
