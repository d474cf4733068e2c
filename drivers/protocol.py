"""Wire formats of the reference trackers (spec: docs/protocol-trackers.md).

- The 37-byte little-endian pose payload shared by HID, serial and USB.
- Serial binary frames: ``0x00 | COBS(body | crc16_le) | 0x00`` with body = ``version | type |
  payload`` and CRC-16/CCITT-FALSE over body; `FrameDeframer` splits a byte stream and resyncs.
- The ``$POSE,…*XX`` text line protocol with an NMEA XOR checksum; `LineDeframer` splits lines.
- Sequence numbers modulo 256 compared with wrap-around.

Parsers raise `ProtocolError` whose `kind` names the fault counter (`ErrorKind`); deframers return
faults in-line with good payloads so a source can count them and keep going.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.base import ErrorKind

POSE_STRUCT = struct.Struct("<IBBH3f4fB")
POSE_PAYLOAD_SIZE = POSE_STRUCT.size  # 37
assert POSE_PAYLOAD_SIZE == 37

FRAME_VERSION = 1
FRAME_TYPE_POSE = 1
FRAME_DELIMITER = 0x00
# Longest encoded frame accepted before the run is declared garbage (body 39 + crc 2 + COBS 1).
MAX_ENCODED_FRAME = 64
MAX_TEXT_LINE = 256

U32_MOD = 1 << 32


class ProtocolError(ValueError):
    """A malformed frame/line/payload; `kind` is the counter it belongs to."""

    def __init__(self, kind: ErrorKind, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True, slots=True)
class PosePayload:
    """Decoded pose payload; values are as on the wire (tracking frame, raw device clock)."""

    device_time_us: int  # u32, wraps at 2**32
    seq: int  # u8, per sensor
    sensor: int  # u8: 0 head, 1 left, 2 right (profiles may remap)
    flags: int  # u16 status flags
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w
    buttons: int = 0  # u8

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (*self.position, *self.orientation))


# --- pose payload -------------------------------------------------------------------------------


def pack_pose(p: PosePayload) -> bytes:
    try:
        return POSE_STRUCT.pack(
            p.device_time_us % U32_MOD,
            p.seq % 256,
            p.sensor,
            p.flags,
            *p.position,
            *p.orientation,
            p.buttons,
        )
    except struct.error as exc:
        raise ValueError(f"cannot pack pose payload {p}: {exc}") from None


def unpack_pose(data: bytes | bytearray | memoryview) -> PosePayload:
    if len(data) != POSE_PAYLOAD_SIZE:
        raise ProtocolError(
            ErrorKind.LENGTH, f"pose payload is {len(data)} bytes, expected {POSE_PAYLOAD_SIZE}"
        )
    t, seq, sensor, flags, px, py, pz, qx, qy, qz, qw, buttons = POSE_STRUCT.unpack(data)
    return PosePayload(t, seq, sensor, flags, (px, py, pz), (qx, qy, qz, qw), buttons)


# --- COBS ---------------------------------------------------------------------------------------


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing: the output contains no 0x00 byte."""
    out = bytearray([0])
    code_at, code = 0, 1
    for byte in data:
        if byte == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
            continue
        out.append(byte)
        code += 1
        if code == 0xFF:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    if 0 in data:  # one C-speed scan instead of a check per block
        raise ProtocolError(ErrorKind.FRAMING, f"COBS: zero byte at offset {data.index(0)}")
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if end > n:
            raise ProtocolError(ErrorKind.FRAMING, f"COBS: block at offset {i} runs past the end")
        out += data[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --- CRC-16/CCITT-FALSE ---------------------------------------------------------------------------


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    That is exactly binascii's CRC-CCITT (`crc_hqx`) started from 0xFFFF, which runs in C.
    """
    return binascii.crc_hqx(data, 0xFFFF)


# --- serial binary frames -----------------------------------------------------------------------


def encode_frame(
    payload: bytes, *, version: int = FRAME_VERSION, frame_type: int = FRAME_TYPE_POSE
) -> bytes:
    """One serial frame, with the leading delimiter so garbage before it never swallows it."""
    body = bytes([version, frame_type]) + payload
    crc = crc16_ccitt_false(body).to_bytes(2, "little")
    return b"\x00" + cobs_encode(body + crc) + b"\x00"


def decode_frame(encoded: bytes | bytearray) -> bytes:
    """The pose payload of one COBS-encoded frame (delimiters already stripped)."""
    raw = cobs_decode(encoded)
    if len(raw) < 4:
        raise ProtocolError(ErrorKind.FRAMING, f"frame of {len(raw)} bytes is too short")
    body, crc = raw[:-2], int.from_bytes(raw[-2:], "little")
    if crc16_ccitt_false(body) != crc:
        raise ProtocolError(ErrorKind.CRC, "frame CRC mismatch")
    version, frame_type, payload = body[0], body[1], body[2:]
    if version != FRAME_VERSION:
        raise ProtocolError(ErrorKind.FRAMING, f"frame version {version}, expected 1")
    if frame_type != FRAME_TYPE_POSE:
        raise ProtocolError(ErrorKind.UNKNOWN_REPORT, f"unknown frame type {frame_type}")
    if len(payload) != POSE_PAYLOAD_SIZE:
        raise ProtocolError(
            ErrorKind.LENGTH, f"pose frame carries {len(payload)} bytes, expected 37"
        )
    return payload


class FrameDeframer:
    """Streaming splitter for serial binary frames; resyncs on the next 0x00 after garbage."""

    def __init__(self, max_frame: int = MAX_ENCODED_FRAME) -> None:
        self._buf = bytearray()
        self._max = max_frame
        self._overflowed = False  # inside an over-long run: drop bytes until the next delimiter

    def feed(self, data: bytes | bytearray) -> list[bytes | ProtocolError]:
        """Payloads of the complete frames in `data` (plus buffered bytes), faults in order."""
        out: list[bytes | ProtocolError] = []
        pieces = bytes(data).split(b"\x00")
        for i, piece in enumerate(pieces):
            self._append(piece, out)
            if i == len(pieces) - 1:
                break  # no delimiter after this piece yet: keep it buffered
            if not self._overflowed and self._buf:
                try:
                    out.append(decode_frame(self._buf))
                except ProtocolError as exc:
                    out.append(exc)
            self._overflowed = False
            self._buf.clear()
        return out

    def _append(self, chunk: bytes, out: list[bytes | ProtocolError]) -> None:
        if self._overflowed:
            return
        self._buf += chunk
        if len(self._buf) > self._max:
            self._buf.clear()
            self._overflowed = True
            out.append(ProtocolError(ErrorKind.FRAMING, "no frame delimiter within the max size"))


# --- $POSE text lines ---------------------------------------------------------------------------

TEXT_FIELDS = 11  # sensor, seq, t_us, px, py, pz, qx, qy, qz, qw, buttons


def nmea_checksum(text: bytes) -> int:
    crc = 0
    for byte in text:
        crc ^= byte
    return crc


def encode_text(p: PosePayload) -> bytes:
    # 9 significant digits round-trip float32 exactly.
    floats = ",".join(f"{v:.9g}" for v in (*p.position, *p.orientation))
    inner = f"POSE,{p.sensor},{p.seq % 256},{p.device_time_us % U32_MOD},{floats},{p.buttons}"
    raw = inner.encode("ascii")
    return b"$" + raw + f"*{nmea_checksum(raw):02X}\r\n".encode("ascii")


def parse_text_line(line: bytes | bytearray) -> PosePayload:
    """Parse one ``$POSE`` line (with or without its CR/LF)."""
    line = bytes(line).rstrip(b"\r\n")
    if not line.startswith(b"$") or line.count(b"*") != 1:
        raise ProtocolError(ErrorKind.FRAMING, "text line lacks the '$…*XX' structure")
    inner, _, check = line[1:].partition(b"*")
    try:
        expected = int(check, 16)
    except ValueError:
        raise ProtocolError(ErrorKind.FRAMING, f"bad checksum field {check!r}") from None
    if len(check) != 2:
        raise ProtocolError(ErrorKind.FRAMING, f"bad checksum field {check!r}")
    if nmea_checksum(inner) != expected:
        raise ProtocolError(ErrorKind.CRC, "text line checksum mismatch")
    fields = inner.split(b",")
    if fields[0] != b"POSE":
        raise ProtocolError(ErrorKind.UNKNOWN_REPORT, f"unknown sentence {fields[0]!r}")
    if len(fields) - 1 != TEXT_FIELDS:
        raise ProtocolError(
            ErrorKind.LENGTH, f"$POSE has {len(fields) - 1} fields, expected {TEXT_FIELDS}"
        )
    return _text_fields_to_payload(fields[1:])


def _text_fields_to_payload(f: Sequence[bytes]) -> PosePayload:
    try:
        sensor, seq, t_us, buttons = int(f[0]), int(f[1]), int(f[2]), int(f[10])
        vals = [_to_float32(float(v)) for v in f[3:10]]
    except ValueError:
        raise ProtocolError(ErrorKind.FRAMING, "non-numeric field in $POSE line") from None
    if not (0 <= sensor < 256 and 0 <= seq < 256 and 0 <= t_us < U32_MOD and 0 <= buttons < 256):
        raise ProtocolError(ErrorKind.FRAMING, "integer field out of range in $POSE line")
    return PosePayload(
        t_us,
        seq,
        sensor,
        0,
        (vals[0], vals[1], vals[2]),
        (vals[3], vals[4], vals[5], vals[6]),
        buttons,
    )


_F32 = struct.Struct("<f")


def _to_float32(v: float) -> float:
    """Round to float32 like the binary payload; beyond float32 range becomes ±inf (→ NaN check)."""
    try:
        return float(_F32.unpack(_F32.pack(v))[0])
    except OverflowError:
        return math.copysign(math.inf, v)


class LineDeframer:
    """Streaming splitter for ``$POSE`` lines.

    Bytes before the last '$' of a line are garbage (one FRAMING fault per garbage run); an
    over-long line is cut back to its last '$', so a valid line right after a long run of garbage
    without a newline is still found.
    """

    def __init__(self, max_line: int = MAX_TEXT_LINE) -> None:
        self._buf = bytearray()
        self._max = max_line
        self._dirty = False  # this line's garbage was already counted

    def feed(self, data: bytes | bytearray) -> list[PosePayload | ProtocolError]:
        out: list[PosePayload | ProtocolError] = []
        parts = bytes(data).split(b"\n")
        for i, part in enumerate(parts):
            self._buf += part
            if len(self._buf) > self._max:
                self._trim(out)
            if i == len(parts) - 1:
                break  # no newline yet: keep the partial line
            self._emit(bytes(self._buf), out)
            self._buf.clear()
            self._dirty = False
        return out

    def _trim(self, out: list[PosePayload | ProtocolError]) -> None:
        start = self._buf.rfind(b"$")
        keep = start >= 0 and len(self._buf) - start <= self._max
        self._buf = self._buf[start:] if keep else bytearray()
        self._garbage(out, "text line too long")

    def _garbage(self, out: list[PosePayload | ProtocolError], message: str) -> None:
        if not self._dirty:
            out.append(ProtocolError(ErrorKind.FRAMING, message))
            self._dirty = True

    def _emit(self, line: bytes, out: list[PosePayload | ProtocolError]) -> None:
        line = line.rstrip(b"\r")
        if not line.strip():
            return
        start = line.rfind(b"$")
        if start != 0:
            self._garbage(out, "garbage before '$' in text line")
            if start < 0:
                return
        try:
            out.append(parse_text_line(line[start:]))
        except ProtocolError as exc:
            out.append(exc)


# --- sequence numbers ---------------------------------------------------------------------------


def seq_delta(new: int, old: int, modulo: int = 256) -> int:
    """Signed distance from `old` to `new` modulo `modulo`, in [-modulo/2, modulo/2)."""
    half = modulo // 2
    return ((new - old + half) % modulo) - half


def seq_is_newer(new: int, old: int, modulo: int = 256) -> bool:
    return seq_delta(new, old, modulo) > 0
