"""The pose stream's wire format (docs/protocol.md §4): the `hello`, JSON and binary frames.

Binary frame, version 2 (magic b"S2P2"), little-endian, fixed layout for a given (rotation
format, joints) choice:

    offset size  field
    0      4     magic b"S2P2"
    4      2     u16 version (2)
    6      1     u8 rotation format (0 quat xyzw | 1 rot6d | 2 axis_angle | 3 matrix row-major)
    7      1     u8 joints present (0 | 1)
    8      8     u64 seq
    16     8     i64 t_capture_ns        host clock (monotonic ns of the server)
    24     8     i64 t_assembled_ns
    32     8     i64 t_model_start_ns
    40     8     i64 t_model_end_ns
    48     8     i64 t_publish_ns
    56     8     i64 t_capture_app_ns    capture time on the ingest app's own clock (0: none)
    64     4     u32 flags               FrameFlag bits
    68     2     u16 stride              frames published by the window that produced this one
    70     2     u16 reserved (0)
    72     12    f32 root_translation[3] metres, world
    84     88·k  f32 rotations[22][k]    k = 4, 6, 3 or 9 (local, joint 0 global)
    ...    264   f32 joints[22][3]       only when joints present

Version 1 (magic b"S2P1", still served on request) lacks stride and reserved: root_translation
at 68, rotations at 80.
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model import rotations_np as rnp
from model.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

PROTOCOL = "s2stream.pose"
VERSION = 1  # the protocol's (hello, JSON messages); binary frames are versioned on their own


@dataclass(frozen=True)
class BinaryFormat:
    """One binary frame version: its magic and fixed header (everything before the rotations)."""

    version: int
    magic: bytes
    header: struct.Struct


BINARY_FORMATS: dict[int, BinaryFormat] = {
    1: BinaryFormat(1, b"S2P1", struct.Struct("<4sHBBQqqqqqqI3f")),
    2: BinaryFormat(2, b"S2P2", struct.Struct("<4sHBBQqqqqqqIHH3f")),
}
BINARY_VERSION = 2  # what a subscriber gets unless it asks for another
FORMAT_BY_MAGIC = {f.magic: f for f in BINARY_FORMATS.values()}
MAX_STRIDE = 2**16 - 1  # the u16 of binary v2
ROTATION_FORMATS: dict[str, tuple[int, int]] = {  # name → (wire code, floats per joint)
    "quat": (0, 4),
    "rot6d": (1, 6),
    "axis_angle": (2, 3),
    "matrix": (3, 9),
}
FORMAT_BY_CODE = {code: name for name, (code, _) in ROTATION_FORMATS.items()}
MAX_RATE_RANGE = (0.1, 1000.0)  # a subscriber's max_rate (frames/s): finite, so is 1/max_rate


class FrameFlag(enum.IntFlag):
    """Frame flag bits, allocated once in docs/protocol.md (frame flags)."""

    NONE = 0
    UNTRAINED = 1  # produced by random weights (development only)
    HELD = 2  # a tracker was held over a short gap
    RESUMED = 4  # first frame after the stream restarted (tracking regained, session reset)
    CLOCK_REANCHOR = 8  # first frame after a tracker's time base restarted (reconnect, clock jump)
    ADAPTIVE_STRIDE = 16  # from a window run above the session's stride: the model fell behind
    # Reserved, not yet produced (so clients can name them before a server sends them):
    MODEL_RESTART = 32  # the window was retried after a fault of where it ran (a replica)
    ESTIMATED = 64  # a tracker was missing and its pose was estimated
    BLENDING = 128  # blending back to the tracked estimate after a loss


@dataclass(frozen=True)
class PublishedFrame:
    """One frame leaving the model: world frame, local rotations (22, 3, 3) joint 0 global."""

    seq: int
    local_rot: np.ndarray
    root_translation: np.ndarray
    joints: np.ndarray
    flags: int
    t_capture_ns: int
    t_assembled_ns: int
    t_model_start_ns: int
    t_model_end_ns: int
    t_capture_app_ns: int | None = None
    stride: int = 1  # frames published by the window that produced this one
    body_scale: float = 1.0  # the size S of the skeleton the frame is drawn on
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_stride(self.stride)

    def rotations(self, fmt: str) -> np.ndarray:
        """(22, k) float32 in the named format (computed once per frame and format)."""
        hit = self._cache.get(fmt)
        if hit is None:
            hit = self._cache[fmt] = convert_rotations(self.local_rot, fmt)
        return hit


@dataclass(frozen=True)
class StreamOptions:
    """A subscriber's choices (query options of the pose WebSocket)."""

    format: str = "json"  # json | binary
    rotation: str = "quat"
    positions: bool = False
    max_rate: float | None = None  # frames per second; None: every frame
    binary_version: int = BINARY_VERSION

    def __post_init__(self) -> None:
        if self.format not in ("json", "binary"):
            raise ValueError(f"format={self.format!r}; accepted: json, binary")
        if self.rotation not in ROTATION_FORMATS:
            raise ValueError(f"rotation={self.rotation!r}; accepted: {', '.join(ROTATION_FORMATS)}")
        lo, hi = MAX_RATE_RANGE
        if self.max_rate is not None and not lo <= self.max_rate <= hi:
            raise ValueError(f"max_rate must be in [{lo:g}, {hi:g}] frames/s, got {self.max_rate}")
        if self.binary_version not in BINARY_FORMATS:
            raise ValueError(
                f"binary_version must be {_versions_text()}, got {self.binary_version!r}"
            )


def _versions_text() -> str:
    return " or ".join(str(v) for v in BINARY_FORMATS)


def _check_stride(stride: int) -> None:
    if not 1 <= stride <= MAX_STRIDE:
        raise ValueError(f"stride must be in [1, {MAX_STRIDE}], got {stride}")


def convert_rotations(local_rot: np.ndarray, fmt: str) -> np.ndarray:
    m = np.asarray(local_rot, dtype=np.float64).reshape(NUM_JOINTS, 3, 3)
    if fmt == "matrix":
        out = m.reshape(NUM_JOINTS, 9)
    elif fmt == "rot6d":  # first two COLUMNS, concatenated (c1, c2)
        out = rnp.matrix_to_rot6d(m)
    elif fmt == "quat":
        out = rnp.matrix_to_quat(m)
    elif fmt == "axis_angle":
        out = rnp.matrix_to_axis_angle(m)
    else:
        raise ValueError(
            f"unknown rotation format {fmt!r}; accepted: {', '.join(ROTATION_FORMATS)}"
        )
    return np.ascontiguousarray(out, dtype=np.float32)


def binary_format(version: int) -> BinaryFormat:
    fmt = BINARY_FORMATS.get(version)
    if fmt is None:
        raise ValueError(f"binary version {version!r}; this side knows {_versions_text()}")
    return fmt


def binary_size(rotation: str, positions: bool, version: int = BINARY_VERSION) -> int:
    k = ROTATION_FORMATS[rotation][1]
    head = binary_format(version).header.size
    return head + 4 * NUM_JOINTS * k + (4 * NUM_JOINTS * 3 if positions else 0)


def binary_layout(rotation: str, positions: bool, version: int = BINARY_VERSION) -> dict[str, Any]:
    """The hello's description of one binary version's frame: every field's offset and type."""
    bf = binary_format(version)
    k = ROTATION_FORMATS[rotation][1]
    fields: list[dict[str, Any]] = [
        {"name": "magic", "offset": 0, "type": "bytes4", "value": bf.magic.decode()},
        {"name": "version", "offset": 4, "type": "u16", "value": version},
        {"name": "rotation_format", "offset": 6, "type": "u8", "codes": FORMAT_BY_CODE},
        {"name": "joints_present", "offset": 7, "type": "u8"},
        {"name": "seq", "offset": 8, "type": "u64"},
    ]
    names = ("t_capture_ns", "t_assembled_ns", "t_model_start_ns", "t_model_end_ns")
    for i, name in enumerate((*names, "t_publish_ns", "t_capture_app_ns")):
        fields.append({"name": name, "offset": 16 + 8 * i, "type": "i64"})
    fields.append({"name": "flags", "offset": 64, "type": "u32"})
    if version >= 2:
        fields.append({"name": "stride", "offset": 68, "type": "u16"})
        fields.append({"name": "reserved", "offset": 70, "type": "u16"})
    rot_offset = bf.header.size  # root_translation ends the header
    fields += [
        {"name": "root_translation", "offset": rot_offset - 12, "type": "f32", "shape": [3]},
        {"name": "rotations", "offset": rot_offset, "type": "f32", "shape": [NUM_JOINTS, k]},
    ]
    if positions:
        off = rot_offset + 4 * NUM_JOINTS * k
        fields.append({"name": "joints", "offset": off, "type": "f32", "shape": [NUM_JOINTS, 3]})
    return {
        "endian": "little",
        "version": version,
        "size": binary_size(rotation, positions, version),
        "fields": fields,
    }


def hello(
    *,
    session_id: str,
    options: StreamOptions,
    rest_positions: np.ndarray,
    body: dict[str, Any],
    fps: float,
    untrained: bool,
    model: dict[str, Any],
    resume: dict[str, Any],
    session_state: str,
) -> dict[str, Any]:
    return {
        "type": "hello",
        "protocol": PROTOCOL,
        "version": VERSION,
        "session": session_id,
        "skeleton": {
            "joint_names": list(JOINT_NAMES),
            "parents": list(PARENTS),
            "rest_positions": np.round(rest_positions, 6).tolist(),
        },
        "body": body,
        "fps": fps,
        "rotation": options.rotation,
        "rotation_convention": "local (parent-relative), joint 0 global; quat (x, y, z, w)",
        "positions": options.positions,
        "format": options.format,
        "max_rate": options.max_rate,
        "frame_flags": {f.name.lower(): int(f) for f in FrameFlag if f.name and f.value},
        "binary_version": options.binary_version,
        "binary_layout": binary_layout(options.rotation, options.positions, options.binary_version),
        "world": "right-handed, +Y up, metres",
        "clock": "t_*_ns: server host clock (monotonic ns); t_capture_app_ns: the ingest app's",
        "untrained": untrained,
        "model": model,
        "resume": resume,
        "state": session_state,
    }


def latency_ms(frame: PublishedFrame, t_publish_ns: int) -> dict[str, float]:
    """Per-stage latency (ms): capture→assembled, queued for the model, model, model→publish."""
    f = frame
    return {
        "assemble": (f.t_assembled_ns - f.t_capture_ns) / 1e6,
        "queue": (f.t_model_start_ns - f.t_assembled_ns) / 1e6,
        "model": (f.t_model_end_ns - f.t_model_start_ns) / 1e6,
        "publish": (t_publish_ns - f.t_model_end_ns) / 1e6,
        "total": (t_publish_ns - f.t_capture_ns) / 1e6,
    }


def encode_json(frame: PublishedFrame, opts: StreamOptions, t_publish_ns: int) -> str:
    msg: dict[str, Any] = {
        "type": "frame",
        "seq": frame.seq,
        "t_capture_ns": frame.t_capture_ns,
        "t_assembled_ns": frame.t_assembled_ns,
        "t_model_start_ns": frame.t_model_start_ns,
        "t_model_end_ns": frame.t_model_end_ns,
        "t_publish_ns": t_publish_ns,
        "root_translation": [round(float(v), 6) for v in frame.root_translation],
        "rotations": np.round(frame.rotations(opts.rotation).astype(np.float64), 6).tolist(),
        "flags": int(frame.flags),
        "stride": frame.stride,
        "latency_ms": {k: round(v, 3) for k, v in latency_ms(frame, t_publish_ns).items()},
    }
    if frame.t_capture_app_ns is not None:
        msg["t_capture_app_ns"] = frame.t_capture_app_ns
    if opts.positions:
        msg["joints"] = np.round(frame.joints.astype(np.float64), 6).tolist()
    return json.dumps(msg, separators=(",", ":"))


def encode_binary(frame: PublishedFrame, opts: StreamOptions, t_publish_ns: int) -> bytes:
    """The frame in the subscriber's binary version (`opts.binary_version`)."""
    bf = binary_format(opts.binary_version)
    code, _ = ROTATION_FORMATS[opts.rotation]
    root = np.asarray(frame.root_translation, dtype=np.float32)
    times = (
        frame.seq,
        frame.t_capture_ns,
        frame.t_assembled_ns,
        frame.t_model_start_ns,
        frame.t_model_end_ns,
        t_publish_ns,
        frame.t_capture_app_ns or 0,
        int(frame.flags),
    )
    stride = (frame.stride, 0) if bf.version >= 2 else ()
    head = bf.header.pack(
        bf.magic,
        bf.version,
        code,
        1 if opts.positions else 0,
        *times,
        *stride,
        float(root[0]),
        float(root[1]),
        float(root[2]),
    )
    parts = [head, frame.rotations(opts.rotation).astype("<f4").tobytes()]
    if opts.positions:
        parts.append(np.ascontiguousarray(frame.joints, dtype="<f4").tobytes())
    return b"".join(parts)


@dataclass(frozen=True)
class DecodedFrame:
    """A frame as a client sees it (from JSON or binary)."""

    seq: int
    t_capture_ns: int
    t_assembled_ns: int
    t_model_start_ns: int
    t_model_end_ns: int
    t_publish_ns: int
    t_capture_app_ns: int | None
    flags: int
    root_translation: np.ndarray  # (3,)
    rotations: np.ndarray  # (22, k)
    joints: np.ndarray | None  # (22, 3)
    rotation: str
    stride: int = 1  # frames its window published; 1 where the message has none (binary v1)


def _binary_format_of(data: bytes, expected: int | None) -> BinaryFormat:
    """The version a binary frame claims, its magic and version field agreeing."""
    known = ", ".join(f"{f.magic.decode()} (version {v})" for v, f in BINARY_FORMATS.items())
    bf = FORMAT_BY_MAGIC.get(bytes(data[:4]))
    if bf is None:
        raise ValueError(
            f"not a pose frame: {len(data)} bytes starting {bytes(data[:4])!r}; reads {known}"
        )
    name = bf.magic.decode()
    if len(data) < bf.header.size:
        raise ValueError(f"{name} frame of {len(data)} bytes, its header needs {bf.header.size}")
    (version,) = struct.unpack_from("<H", data, 4)
    if version != bf.version:
        raise ValueError(f"{name} frame with version {version}; reads {known}")
    if expected is not None and version != expected:
        raise ValueError(f"{name} frame (version {version}), expected binary version {expected}")
    return bf


def decode_binary(data: bytes, version: int | None = None) -> DecodedFrame:
    """Parse one binary frame of any known version (or only `version`); ValueError if malformed."""
    if version is not None:
        binary_format(version)  # an unknown expectation is the caller's error, named as such
    bf = _binary_format_of(data, version)
    name = bf.magic.decode()
    fields = bf.header.unpack_from(data)
    code, has_joints = fields[2:4]
    if code not in FORMAT_BY_CODE:
        raise ValueError(f"{name} frame has unknown rotation format code {code}")
    if has_joints not in (0, 1):
        raise ValueError(f"{name} frame has joints-present byte {has_joints}, must be 0 or 1")
    fmt = FORMAT_BY_CODE[code]
    size = binary_size(fmt, bool(has_joints), bf.version)
    if len(data) != size:
        raise ValueError(f"{name} frame of {len(data)} bytes, layout needs {size}")
    stride = 1
    if bf.version >= 2:
        stride = fields[12]  # fields[13] is reserved: ignored, so it can gain a meaning
        if stride < 1:
            raise ValueError(f"{name} frame has stride {stride}, must be at least 1")
    k = ROTATION_FORMATS[fmt][1]
    head = bf.header.size
    rot = np.frombuffer(data, "<f4", NUM_JOINTS * k, head).reshape(NUM_JOINTS, k)
    joints = None
    if has_joints:
        off = head + 4 * NUM_JOINTS * k
        joints = np.frombuffer(data, "<f4", NUM_JOINTS * 3, off).reshape(NUM_JOINTS, 3)
    seq, t_cap, t_asm, t_ms, t_me, t_pub, t_app, flags = fields[4:12]
    return DecodedFrame(
        seq, t_cap, t_asm, t_ms, t_me, t_pub, t_app or None, flags,
        np.array(fields[-3:], dtype=np.float32), rot, joints, fmt, stride,
    )  # fmt: skip


def decode_json(msg: dict[str, Any], rotation: str) -> DecodedFrame:
    """A JSON `frame` message (already parsed) as arrays; ValueError naming the key."""
    try:
        k = ROTATION_FORMATS[rotation][1]
        rot = np.asarray(msg["rotations"], dtype=np.float32)
        if rot.shape != (NUM_JOINTS, k):
            raise ValueError(f"rotations has shape {rot.shape}, expected {(NUM_JOINTS, k)}")
        joints = msg.get("joints")
        stride = msg.get("stride", 1)  # absent from an older server's frames
        if not isinstance(stride, int) or isinstance(stride, bool) or stride < 1:
            raise ValueError(f"stride must be an integer of at least 1, got {stride!r}")
        return DecodedFrame(
            int(msg["seq"]),
            int(msg["t_capture_ns"]),
            int(msg["t_assembled_ns"]),
            int(msg["t_model_start_ns"]),
            int(msg["t_model_end_ns"]),
            int(msg["t_publish_ns"]),
            msg.get("t_capture_app_ns"),
            int(msg["flags"]),
            np.asarray(msg["root_translation"], dtype=np.float32).reshape(3),
            rot,
            None if joints is None else np.asarray(joints, dtype=np.float32).reshape(NUM_JOINTS, 3),
            rotation,
            stride,
        )
    except KeyError as exc:
        raise ValueError(f"JSON frame lacks key {exc}") from None
