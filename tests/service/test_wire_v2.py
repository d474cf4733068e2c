"""Binary frame version 2 and the frame's stride: layout, versions told apart, malformed messages,
the `binary_version` option (parsed, refused, served by the real server)."""

from __future__ import annotations

import asyncio
import json
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from service_server import Server
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from model import rotations_np as rnp
from service import wire
from service.client import PoseStream, decode_message
from service.routers.ws import stream_options

PROTOCOL_DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
ROTATIONS = sorted(wire.ROTATION_FORMATS)
# docs/protocol.md §4.3: (rotation) → (size without joints, size with joints), per version.
SIZES = {
    1: {"quat": (432, 696), "rot6d": (608, 872), "axis_angle": (344, 608), "matrix": (872, 1136)},
    2: {"quat": (436, 700), "rot6d": (612, 876), "axis_angle": (348, 612), "matrix": (876, 1140)},
}
STRUCT_OF_TYPE = {"bytes4": "4s", "u8": "B", "u16": "H", "u32": "I", "u64": "Q", "i64": "q"}


def _frame(seed: int = 0, *, stride: int = 1) -> wire.PublishedFrame:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(22, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return wire.PublishedFrame(
        seq=41 + seed,
        local_rot=rnp.quat_to_matrix(q).astype(np.float32),
        root_translation=np.array([0.5, 1.25, -2.0], dtype=np.float32),
        joints=rng.normal(size=(22, 3)).astype(np.float32),
        flags=int(wire.FrameFlag.ADAPTIVE_STRIDE | wire.FrameFlag.HELD),
        t_capture_ns=1_000,
        t_assembled_ns=2_000,
        t_model_start_ns=3_000,
        t_model_end_ns=4_000,
        t_capture_app_ns=9_000,
        stride=stride,
    )


def _binary(version: int, rotation: str = "quat", positions: bool = True, stride: int = 3) -> bytes:
    opts = wire.StreamOptions("binary", rotation, positions, binary_version=version)
    return wire.encode_binary(_frame(stride=stride), opts, 5_000)


def _patched(data: bytes, offset: int, fmt: str, value: object) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, value)
    return bytes(out)


# --- layout -----------------------------------------------------------------------------------


def test_v2_inserts_stride_and_reserved_after_flags() -> None:
    v2 = {f["name"]: f["offset"] for f in wire.binary_layout("quat", True, 2)["fields"]}
    v1 = {f["name"]: f["offset"] for f in wire.binary_layout("quat", True, 1)["fields"]}
    assert (v2["flags"], v2["stride"], v2["reserved"]) == (64, 68, 70)
    assert (v2["root_translation"], v2["rotations"], v2["joints"]) == (72, 84, 84 + 352)
    assert (v1["root_translation"], v1["rotations"], v1["joints"]) == (68, 80, 80 + 352)
    assert "stride" not in v1 and "reserved" not in v1
    assert set(v2) - set(v1) == {"stride", "reserved"}
    assert wire.binary_layout("quat", True)["version"] == 2  # the default is the newest


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("rotation", ROTATIONS)
def test_sizes_are_the_documented_ones(version: int, rotation: str) -> None:
    for positions, size in zip((False, True), SIZES[version][rotation], strict=True):
        assert wire.binary_size(rotation, positions, version) == size
        assert len(_binary(version, rotation, positions)) == size
        assert wire.binary_layout(rotation, positions, version)["size"] == size


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("rotation", ROTATIONS)
@pytest.mark.parametrize("positions", [False, True])
def test_every_layout_field_reads_back_what_was_encoded(
    version: int, rotation: str, positions: bool
) -> None:
    """A client that parses by the hello's `binary_layout` alone gets the frame's values."""
    f = _frame(stride=7)
    data = _binary(version, rotation, positions, stride=7)
    expected: dict[str, Any] = {
        "magic": f"S2P{version}".encode(),
        "version": version,
        "rotation_format": wire.ROTATION_FORMATS[rotation][0],
        "joints_present": int(positions),
        "seq": f.seq,
        "t_capture_ns": 1_000,
        "t_assembled_ns": 2_000,
        "t_model_start_ns": 3_000,
        "t_model_end_ns": 4_000,
        "t_publish_ns": 5_000,
        "t_capture_app_ns": 9_000,
        "flags": f.flags,
        "stride": 7,
        "reserved": 0,
        "root_translation": f.root_translation,
        "rotations": f.rotations(rotation),
        "joints": f.joints,
    }
    layout = wire.binary_layout(rotation, positions, version)
    end = 0
    for field in layout["fields"]:
        name, off = field["name"], field["offset"]
        if field["type"] == "f32":
            n = int(np.prod(field["shape"]))
            got = np.frombuffer(data, "<f4", n, off).reshape(field["shape"])
            np.testing.assert_allclose(got, expected[name], atol=1e-6, err_msg=name)
            end = max(end, off + 4 * n)
        else:
            fmt = "<" + STRUCT_OF_TYPE[field["type"]]
            assert struct.unpack_from(fmt, data, off)[0] == expected[name], name
            end = max(end, off + struct.calcsize(fmt))
    assert end == len(data) == layout["size"]  # the fields cover the whole message


def _protocol_section_4_3() -> str:
    text = PROTOCOL_DOC.read_text()
    return text[text.index("### 4.3 Binary frame") : text.index("#### Frame flags")]


def test_the_protocol_doc_tables_are_the_layouts() -> None:
    """docs/protocol.md §4.3: the v2 table's offsets and the sizes given for both versions."""
    section = _protocol_section_4_3()
    documented: dict[str, int] = {}
    for row in re.findall(
        r"^\| (\d+(?: \+ 88·k)?) \| [^|]+ \| [^|]+ \| ([^|]+) \|$", section, re.M
    ):
        offset, field = row
        name = re.split(r"[ :(]", field.strip())[0]
        if field.startswith("joints present"):
            name = "joints_present"
        name = {"rotation": "rotation_format"}.get(name, name)
        base, *plus_rotations = offset.split(" + ")
        documented[name] = int(base) + (88 * 4 if plus_rotations else 0)  # quat: k = 4
    layout = {f["name"]: f["offset"] for f in wire.binary_layout("quat", True, 2)["fields"]}
    assert documented == layout
    sizes = re.findall(r"(quat|rot6d|axis_angle|matrix) (\d+)/(\d+)", section)
    assert len(sizes) == 8  # v2's sentence, then v1's
    for version, found in ((2, sizes[:4]), (1, sizes[4:])):
        assert {r: (int(a), int(b)) for r, a, b in found} == SIZES[version]


def test_the_hello_describes_the_version_the_subscriber_gets() -> None:
    def hello(version: int) -> dict[str, Any]:
        opts = wire.StreamOptions("binary", "rot6d", True, binary_version=version)
        return wire.hello(
            session_id="s",
            options=opts,
            rest_positions=np.zeros((22, 3)),
            body={"scale": 1.0, "source": "none"},
            fps=30.0,
            untrained=True,
            model={},
            resume={},
            session_state="live",
        )

    for version in (1, 2):
        h = hello(version)
        assert h["binary_version"] == version and h["version"] == wire.VERSION
        assert h["binary_layout"] == wire.binary_layout("rot6d", True, version)
        assert h["binary_layout"]["size"] == SIZES[version]["rot6d"][1]
    assert json.loads(json.dumps(hello(2)))["frame_flags"]["adaptive_stride"] == 16


# --- stride -----------------------------------------------------------------------------------


def test_json_frame_carries_the_stride_after_the_flags() -> None:
    text = wire.encode_json(_frame(stride=4), wire.StreamOptions(), 5_000)
    msg = json.loads(text)
    keys = list(msg)
    assert msg["stride"] == 4 and keys.index("stride") == keys.index("flags") + 1
    d = decode_message(text, "quat")
    assert isinstance(d, wire.DecodedFrame) and d.stride == 4


def test_a_json_frame_without_stride_is_stride_one() -> None:
    msg = json.loads(wire.encode_json(_frame(stride=4), wire.StreamOptions(), 5_000))
    del msg["stride"]  # an older server's frame
    assert wire.decode_json(msg, "quat").stride == 1


@pytest.mark.parametrize("bad", [0, -2, "2", 1.5, True, None])
def test_a_bad_json_stride_is_named(bad: object) -> None:
    msg = json.loads(wire.encode_json(_frame(), wire.StreamOptions(), 5_000))
    msg["stride"] = bad
    with pytest.raises(ValueError, match="stride must be an integer of at least 1"):
        wire.decode_json(msg, "quat")


@pytest.mark.parametrize("stride", [0, -1, wire.MAX_STRIDE + 1])
def test_a_published_frame_refuses_a_stride_the_wire_cannot_carry(stride: int) -> None:
    with pytest.raises(ValueError, match=f"stride must be in \\[1, 65535\\], got {stride}"):
        _frame(stride=stride)


def test_binary_v2_carries_the_stride_and_v1_reads_as_one() -> None:
    assert wire.decode_binary(_binary(2, stride=wire.MAX_STRIDE)).stride == wire.MAX_STRIDE
    assert wire.decode_binary(_binary(1, stride=9)).stride == 1


# --- versions told apart, malformed messages --------------------------------------------------


@pytest.mark.parametrize(("sent", "asked"), [(2, 1), (1, 2)])
def test_a_frame_of_another_version_than_asked_is_named(sent: int, asked: int) -> None:
    data = _binary(sent)
    match = f"S2P{sent} frame \\(version {sent}\\), expected binary version {asked}"
    with pytest.raises(ValueError, match=match):
        wire.decode_binary(data, asked)
    with pytest.raises(ValueError, match=match):
        decode_message(data, "quat", asked)
    assert wire.decode_binary(data, sent).seq == 41  # asked for what it is: read


@pytest.mark.parametrize(("layout", "label"), [(2, 1), (1, 2)])
def test_a_frame_labelled_with_the_other_version_is_the_wrong_size(layout: int, label: int) -> None:
    """The magic and version say one layout, the bytes follow the other: never misread."""
    data = _binary(layout)
    relabelled = f"S2P{label}".encode() + struct.pack("<H", label) + data[6:]
    need = SIZES[label]["quat"][1]
    with pytest.raises(ValueError, match=f"S2P{label} frame of {len(data)} bytes.*needs {need}"):
        wire.decode_binary(relabelled)


def test_an_unknown_expected_version_is_the_callers_error() -> None:
    with pytest.raises(ValueError, match="binary version 3; this side knows 1 or 2"):
        wire.decode_binary(_binary(2), 3)


@pytest.mark.parametrize("positions", [False, True])
def test_a_truncated_or_padded_v2_frame_is_refused(positions: bool) -> None:
    data = _binary(2, "matrix", positions)
    for n in (0, 3, 4, 6, 70, 83, 84, 85, len(data) - 4, len(data) - 1):
        with pytest.raises(ValueError, match=r"S2P2 frame of|not a pose frame"):
            wire.decode_binary(data[:n])
    with pytest.raises(ValueError, match=f"S2P2 frame of {len(data) + 4} bytes, layout needs"):
        wire.decode_binary(data + bytes(4))


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "match"),
    [
        (68, "<H", 0, "stride 0, must be at least 1"),
        (6, "<B", 9, "unknown rotation format code 9"),
        (7, "<B", 2, "joints-present byte 2, must be 0 or 1"),
    ],
)
def test_a_bad_v2_header_field_is_named(offset: int, fmt: str, value: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        wire.decode_binary(_patched(_binary(2), offset, fmt, value))


def test_the_reserved_field_is_ignored_by_readers() -> None:
    assert wire.decode_binary(_patched(_binary(2, stride=5), 70, "<H", 0xBEEF)).stride == 5


def _decode_or_refuse(data: bytes) -> None:
    """Only a ValueError may come out of the decoder: anything else escapes and fails the test."""
    try:
        d = wire.decode_binary(data)
    except ValueError:
        return
    assert d.stride >= 1 and d.rotations.shape[0] == 22


@given(data=st.binary(max_size=1_200))
def test_random_bytes_raise_only_value_error(data: bytes) -> None:
    _decode_or_refuse(data)


@given(version=st.sampled_from([1, 2]), rest=st.binary(max_size=1_200))
def test_random_bodies_behind_a_valid_magic_raise_only_value_error(
    version: int, rest: bytes
) -> None:
    _decode_or_refuse(f"S2P{version}".encode() + struct.pack("<H", version) + rest)


@given(
    version=st.sampled_from([1, 2]),
    rotation=st.sampled_from(ROTATIONS),
    positions=st.booleans(),
    edits=st.lists(st.tuples(st.integers(0, 1_200), st.integers(0, 255)), max_size=8),
    cut=st.integers(0, 8),
)
def test_mutated_frames_raise_only_value_error(
    version: int, rotation: str, positions: bool, edits: list[tuple[int, int]], cut: int
) -> None:
    data = bytearray(_binary(version, rotation, positions))
    for pos, byte in edits:
        data[pos % len(data)] = byte
    _decode_or_refuse(bytes(data[: len(data) - cut]))


# --- the `binary_version` option ----------------------------------------------------------------


def test_binary_version_option_parses_with_v2_by_default() -> None:
    assert stream_options({})[0].binary_version == 2
    assert stream_options({"format": "binary", "binary_version": "1"})[0].binary_version == 1
    assert stream_options({"binary_version": "2"})[0].binary_version == 2


@pytest.mark.parametrize("bad", ["0", "3", "x", "", "1.0", " 2", "-1", "99999999999999999999"])
def test_bad_binary_version_option_names_the_option_and_its_range(bad: str) -> None:
    with pytest.raises(ValueError, match=f"binary_version={bad!r}; accepted: 1 or 2"):
        stream_options({"binary_version": bad})


def test_the_client_refuses_a_bad_binary_version_before_connecting() -> None:
    with pytest.raises(ValueError, match="binary_version must be 1 or 2, got 5"):
        PoseStream("ws://127.0.0.1:9/v1/sessions/x/pose", binary_version=5)


@pytest.mark.parametrize("query", ["binary_version=3", "binary_version=v2", "binary_version="])
def test_the_server_refuses_a_bad_binary_version_before_the_handshake(
    server: Server, query: str
) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": "ingest:"})["id"]

    async def main() -> tuple[int, str]:
        try:
            async with connect(f"{rest.ws_url(sid)}?format=binary&{query}"):
                return 101, ""
        except InvalidStatus as exc:
            return exc.response.status_code, bytes(exc.response.body or b"").decode()

    status, body = asyncio.run(main())
    rest.delete_session(sid)
    assert status == 400
    assert "binary_version" in body and "accepted: 1 or 2" in body


async def _first_frame(url: str) -> tuple[dict[str, Any], str | bytes]:
    async with connect(url, max_size=None) as ws:
        hello = json.loads(await ws.recv())
        while True:
            msg = await asyncio.wait_for(ws.recv(), 60)
            if isinstance(msg, bytes) or json.loads(msg).get("type") == "frame":
                return hello, msg


def test_the_server_sends_v2_by_default_and_v1_on_request(
    server: Server, walk_recording: Path
) -> None:
    rest = server.rest()
    body = {"source": f"replay+hid:{walk_recording}?loop=1", "scene": "floor"}
    sid = rest.create_session(body)["id"]
    url = f"{rest.ws_url(sid)}?positions=1&rotation=axis_angle"

    async def main() -> list[tuple[dict[str, Any], str | bytes]]:
        return list(
            await asyncio.gather(
                _first_frame(url + "&format=binary"),
                _first_frame(url + "&format=binary&binary_version=1"),
                _first_frame(url + "&format=json"),
            )
        )

    async def through_the_client() -> tuple[dict[str, Any] | None, wire.DecodedFrame]:
        async with PoseStream(
            rest.ws_url(sid), format="binary", binary_version=1, reconnect=False
        ) as stream:
            async for frame in stream:
                return stream.hello, frame
        raise AssertionError("the stream ended before a frame")

    try:
        (h2, v2), (h1, v1), (hj, js) = asyncio.run(main())
        client_hello, client_frame = asyncio.run(through_the_client())
    except TimeoutError:
        info = rest.session(sid)
        raise AssertionError(f"no frame: session {info['state']}, {info.get('error')}") from None
    finally:
        rest.delete_session(sid)
    assert isinstance(v2, bytes) and isinstance(v1, bytes) and isinstance(js, str)
    assert v2[:4] == b"S2P2" and v1[:4] == b"S2P1"
    assert (h2["binary_version"], h1["binary_version"], hj["binary_version"]) == (2, 1, 2)
    assert len(v2) == h2["binary_layout"]["size"] == SIZES[2]["axis_angle"][1]
    assert len(v1) == h1["binary_layout"]["size"] == SIZES[1]["axis_angle"][1]
    for frame in (wire.decode_binary(v2), wire.decode_json(json.loads(js), "axis_angle")):
        # Every frame came from a window of at least one frame; a raised one is flagged.
        assert frame.stride >= 1
        assert frame.joints is not None and frame.rotations.shape == (22, 3)
    assert "stride" in json.loads(js)
    assert wire.decode_binary(v1).stride == 1
    assert client_hello is not None and client_hello["binary_version"] == 1
    assert client_frame.stride == 1 and client_frame.rotation == "quat"
