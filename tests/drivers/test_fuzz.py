"""Fuzz / property tests: garbage, flipped bits, truncation, NaN/inf and absurd times into every
parser and every source. Nothing escapes, each injected fault lands in ITS OWN counter, and every
valid frame after the garbage is still delivered."""

from __future__ import annotations

import asyncio
import math
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import ErrorKind
from drivers.ingest import IngestSource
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
    unpack_pose,
)
from tests.drivers.harness import RIG_FACTORIES, HidRig, SerialRig, UsbRig, pose, take

WIRE_KINDS = {ErrorKind.CRC, ErrorKind.FRAMING, ErrorKind.LENGTH, ErrorKind.UNKNOWN_REPORT}
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False, min_value=-100, max_value=100)
good_payloads = st.lists(
    st.tuples(f32, f32, f32).map(lambda p: (p[0], p[1], p[2])), min_size=1, max_size=8
).map(lambda ps: [pose(i, 1000 * (i + 1), position=p) for i, p in enumerate(ps)])


# --- parsers ------------------------------------------------------------------------------------


@given(st.binary(max_size=300))
def test_parsers_raise_only_protocol_errors(data: bytes) -> None:
    for parse in (cobs_decode, decode_frame, unpack_pose, parse_text_line):
        try:
            parse(data)
        except ProtocolError as exc:
            assert exc.kind in ErrorKind
    items = [*FrameDeframer().feed(data), *LineDeframer().feed(data)]
    for item in items:
        assert isinstance(item, bytes | PosePayload | ProtocolError)
        if isinstance(item, bytes):
            assert len(item) == POSE_PAYLOAD_SIZE


def _good(items: list) -> list:
    return [i for i in items if not isinstance(i, ProtocolError)]


@given(garbage=st.binary(max_size=400), payloads=good_payloads, chunk=st.integers(1, 64))
def test_every_frame_after_garbage_is_delivered(garbage: bytes, payloads: list, chunk: int) -> None:
    stream = garbage + b"".join(encode_frame(pack_pose(p)) for p in payloads)
    d = FrameDeframer()
    out = [item for i in range(0, len(stream), chunk) for item in d.feed(stream[i : i + chunk])]
    good = [unpack_pose(b) for b in _good(out)]
    assert good[-len(payloads) :] == payloads


@given(garbage=st.binary(max_size=400), payloads=good_payloads, chunk=st.integers(1, 64))
def test_every_line_after_garbage_is_delivered(garbage: bytes, payloads: list, chunk: int) -> None:
    stream = garbage + b"".join(encode_text(p) for p in payloads)
    d = LineDeframer()
    out = [item for i in range(0, len(stream), chunk) for item in d.feed(stream[i : i + chunk])]
    assert _good(out)[-len(payloads) :] == payloads


@given(payloads=good_payloads, data=st.data())
def test_a_flipped_bit_loses_only_its_own_frame(payloads: list, data: st.DataObject) -> None:
    frames = [encode_frame(pack_pose(p)) for p in payloads]
    k = data.draw(st.integers(0, len(frames) - 1))
    bit = data.draw(st.integers(0, 8 * len(frames[k]) - 1))
    hit = bytearray(frames[k])
    hit[bit // 8] ^= 1 << (bit % 8)
    # One more good frame after them: a flipped closing delimiter of the last frame leaves that
    # frame open (it may still be arriving) until the next frame's delimiter ends it.
    closing = encode_frame(pack_pose(payloads[0]))
    out = FrameDeframer().feed(b"".join([*frames[:k], bytes(hit), *frames[k + 1 :], closing]))
    good = [unpack_pose(b) for b in _good(out)]
    assert good == payloads[:k] + payloads[k + 1 :] + payloads[:1]
    faults = [i.kind for i in out if isinstance(i, ProtocolError)]
    assert faults and set(faults) <= WIRE_KINDS


@given(payloads=good_payloads, data=st.data())
def test_a_truncated_frame_or_line_loses_only_itself(payloads: list, data: st.DataObject) -> None:
    k = data.draw(st.integers(0, len(payloads) - 1))
    framings = [
        (lambda p: encode_frame(pack_pose(p)), FrameDeframer()),
        (encode_text, LineDeframer()),
    ]
    for encode, deframer in framings:
        chunks = [encode(p) for p in payloads]
        cut = data.draw(st.integers(1, len(chunks[k]) - 2))
        chunks[k] = chunks[k][:cut]
        out = deframer.feed(b"".join(chunks))
        good = _good(out)
        if good and isinstance(good[0], bytes):
            good = [unpack_pose(b) for b in good]
        assert good == payloads[:k] + payloads[k + 1 :]


@given(st.sampled_from([math.nan, math.inf, -math.inf]), st.integers(0, 6))
def test_nan_and_inf_survive_both_encodings_for_the_validator(bad: float, index: int) -> None:
    values = [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    values[index] = bad
    v = values
    p = PosePayload(5, 1, 0, 0, (v[0], v[1], v[2]), (v[3], v[4], v[5], v[6]), 0)
    for decoded in (unpack_pose(pack_pose(p)), parse_text_line(encode_text(p))):
        assert not decoded.is_finite()


# --- every source: injected faults each in their own counter ----------------------------------

PAYLOAD_FAULTS = [ErrorKind.NAN, ErrorKind.SEQUENCE, ErrorKind.TIMESTAMP, ErrorKind.UNKNOWN_SENSOR]


def _frame(version: int, frame_type: int, payload: bytes, crc_xor: int = 0) -> bytes:
    body = bytes([version, frame_type]) + payload
    crc = (crc16_ccitt_false(body) ^ crc_xor).to_bytes(2, "little")
    return b"\x00" + cobs_encode(body + crc) + b"\x00"


def _text(inner: bytes, checksum_xor: int = 0) -> bytes:
    return b"$" + inner + b"*%02X\r\n" % (nmea_checksum(inner) ^ checksum_xor)


def _wire_faults(rig_name: str, p: PosePayload) -> dict[ErrorKind, bytes]:
    """One wire-level fault of each kind the rig's transport can carry, built around `p`."""
    raw = pack_pose(p)
    if rig_name == "hid":
        return {ErrorKind.UNKNOWN_REPORT: b"\x05" + raw, ErrorKind.LENGTH: b"\x01" + raw[:30]}
    if rig_name == "usb":
        return {ErrorKind.LENGTH: raw + b"\x00\x00"}
    if rig_name == "serial-cobs":
        return {
            ErrorKind.CRC: _frame(1, 1, raw, crc_xor=0x0400),
            ErrorKind.FRAMING: b"\x00\x09\x11\x22\x00",  # COBS block runs past the end
            ErrorKind.LENGTH: _frame(1, 1, raw[:-1]),
            ErrorKind.UNKNOWN_REPORT: _frame(1, 7, raw),
        }
    if rig_name == "serial-text":
        line = encode_text(p)
        inner = line[1 : line.index(b"*")]
        return {
            ErrorKind.CRC: _text(inner, checksum_xor=0x5A),
            ErrorKind.FRAMING: b"$POSE,0,1,2\r\n",  # no '*XX' checksum
            ErrorKind.LENGTH: _text(b"POSE,0,1,2,3"),
            ErrorKind.UNKNOWN_REPORT: _text(b"GPGGA,1,2,3"),
        }
    return {}


def _encode(rig_name: str, p: PosePayload) -> bytes:
    if rig_name == "serial-cobs":
        return encode_frame(pack_pose(p))
    if rig_name == "serial-text":
        return encode_text(p)
    if rig_name == "hid":
        return b"\x01" + pack_pose(p)
    return pack_pose(p)


def _payload_fault(kind: ErrorKind, last: PosePayload, nxt: PosePayload) -> PosePayload:
    if kind is ErrorKind.NAN:
        return PosePayload(
            nxt.device_time_us, nxt.seq, 0, 0, (0.0, math.inf, 0.0), (0.0, 0.0, math.nan, 1.0)
        )
    if kind is ErrorKind.SEQUENCE:
        return last  # a duplicate
    if kind is ErrorKind.TIMESTAMP:
        return pose(nxt.seq, last.device_time_us + 7_200_000_000)  # two hours ahead: absurd
    return pose(nxt.seq, nxt.device_time_us, sensor=200)


def _run_fault_stream(rig_name: str, kinds: list[ErrorKind]) -> None:
    """good, (fault, good)*: each fault followed by a good payload, so the last good one proves
    every fault before it was processed."""

    async def main() -> None:
        rig = RIG_FACTORIES[rig_name]()
        await rig.open()
        goods = [pose(i, 2**32 - 40_000 + 10_000 * i) for i in range(len(kinds) + 1)]
        try:
            if isinstance(rig, HidRig | SerialRig | UsbRig):
                wire = [_encode(rig_name, goods[0])]
                for i, kind in enumerate(kinds):
                    fault = _wire_faults(rig_name, goods[i + 1]).get(kind)
                    if fault is None:
                        fault = _encode(rig_name, _payload_fault(kind, goods[i], goods[i + 1]))
                    wire += [fault, _encode(rig_name, goods[i + 1])]
                rig.send_wire(wire)
            else:
                sent = [goods[0]]
                for i, kind in enumerate(kinds):
                    sent += [_payload_fault(kind, goods[i], goods[i + 1]), goods[i + 1]]
                await rig.send(sent)
            got = await take(rig.source, len(goods))
            assert [s.seq for s in got] == [g.seq for g in goods]
            assert [s.t_device_us for s in got] == [g.device_time_us for g in goods]
            errors = {k: v for k, v in rig.source.status.errors.items() if v}
            assert errors == dict(Counter(kinds))
        finally:
            await rig.close()

    asyncio.run(main())


def _kinds_for(rig_name: str) -> list[ErrorKind]:
    return sorted({*PAYLOAD_FAULTS, *_wire_faults(rig_name, pose(0, 0))})


@pytest.mark.parametrize("rig_name", sorted(RIG_FACTORIES))
@settings(max_examples=12)
@given(data=st.data())
def test_each_injected_fault_lands_in_its_own_counter(rig_name: str, data: st.DataObject) -> None:
    kinds = data.draw(st.lists(st.sampled_from(_kinds_for(rig_name)), min_size=1, max_size=12))
    _run_fault_stream(rig_name, kinds)


@pytest.mark.parametrize("rig_name", sorted(RIG_FACTORIES))
def test_every_fault_kind_once(rig_name: str) -> None:
    """Deterministic companion of the property above: all kinds the rig can carry, once each."""
    _run_fault_stream(rig_name, _kinds_for(rig_name))


@pytest.mark.parametrize("rig_name", ["hid", "usb", "serial-cobs", "serial-text"])
@settings(max_examples=15)
# Junk of exactly a report's size would be a structurally valid pose with a random clock: not junk.
@given(
    junk=st.lists(
        st.binary(min_size=1, max_size=80).filter(lambda b: len(b) not in (37, 38)),
        min_size=1,
        max_size=6,
    )
)
def test_random_wire_junk_never_breaks_a_source(rig_name: str, junk: list[bytes]) -> None:
    async def main() -> None:
        rig = RIG_FACTORIES[rig_name]()
        assert isinstance(rig, HidRig | SerialRig | UsbRig)
        await rig.open()
        goods = [pose(i, 1000 * (i + 1)) for i in range(3)]
        try:
            rig.send_wire([*junk, *(_encode(rig_name, g) for g in goods)])
            got = await take(rig.source, 3)
            assert [s.seq for s in got] == [0, 1, 2]
            assert rig.source.status.connected
        finally:
            await rig.close()

    asyncio.run(main())


any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)
push_args = st.tuples(
    st.one_of(st.integers(-5, 300), st.sampled_from(["head", "left_hand", "right_hand", "tail"])),
    st.lists(any_float, min_size=0, max_size=5),
    st.lists(any_float, min_size=0, max_size=5),
    st.one_of(st.none(), st.integers(0, 2**62)),
    st.one_of(st.none(), st.integers(-(2**40), 2**40)),
)


@settings(max_examples=40)
@given(st.lists(push_args, max_size=30))
def test_random_pushes_into_the_ingest_source_are_counted_never_raised(pushes: list) -> None:
    """Every push is either a delivered sample or exactly one counted fault."""

    async def main() -> None:
        rig = RIG_FACTORIES["ingest"]()
        await rig.open()
        source = rig.source
        assert isinstance(source, IngestSource)
        accepted = 0
        for role, pos, ori, t_device_us, seq in pushes:
            accepted += source.push(role, pos, ori, t_device_us=t_device_us, seq=seq)
        status = source.status
        assert status.samples == accepted
        assert sum(status.errors.values()) == len(pushes) - accepted
        assert len(await take(source, accepted)) == accepted
        await rig.close()

    asyncio.run(main())
