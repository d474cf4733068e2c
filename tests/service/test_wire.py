"""Wire format: binary layout matches the hello's description, every rotation format round-trips
in both binary versions."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.base import Role
from model import rotations_np as rnp
from service import ingest_wire, wire
from service.client import decode_message


def _frame(seed: int, *, app: int | None = None, stride: int = 1) -> wire.PublishedFrame:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(22, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return wire.PublishedFrame(
        seq=seed,
        local_rot=rnp.quat_to_matrix(q).astype(np.float32),
        root_translation=rng.normal(size=3).astype(np.float32),
        joints=rng.normal(size=(22, 3)).astype(np.float32),
        flags=int(wire.FrameFlag.UNTRAINED | wire.FrameFlag.HELD),
        t_capture_ns=1_000,
        t_assembled_ns=2_000,
        t_model_start_ns=3_000,
        t_model_end_ns=4_000,
        t_capture_app_ns=app,
        stride=stride,
    )


@given(seed=st.integers(0, 10_000), rotation=st.sampled_from(sorted(wire.ROTATION_FORMATS)),
       positions=st.booleans(), version=st.sampled_from([1, 2]),
       stride=st.integers(1, wire.MAX_STRIDE))  # fmt: skip
def test_binary_round_trip_every_format(
    seed: int, rotation: str, positions: bool, version: int, stride: int
) -> None:
    f = _frame(seed, app=123_456, stride=stride)
    opts = wire.StreamOptions("binary", rotation, positions, binary_version=version)
    data = wire.encode_binary(f, opts, 5_000)
    assert data[:4] == f"S2P{version}".encode()
    assert struct.unpack_from("<H", data, 4)[0] == version
    assert len(data) == wire.binary_layout(rotation, positions, version)["size"]
    assert len(data) == wire.binary_size(rotation, positions, version)
    d = wire.decode_binary(data)
    assert d.stride == (stride if version == 2 else 1)  # v1 has no room for it
    assert (d.seq, d.t_capture_ns, d.t_publish_ns, d.t_capture_app_ns) == (
        seed,
        1_000,
        5_000,
        123_456,
    )
    assert d.flags == f.flags and d.rotation == rotation
    np.testing.assert_allclose(d.rotations, f.rotations(rotation), atol=1e-6)
    np.testing.assert_allclose(d.root_translation, f.root_translation, atol=1e-6)
    assert (d.joints is not None) == positions


@pytest.mark.parametrize("rotation", sorted(wire.ROTATION_FORMATS))
def test_every_format_encodes_the_same_rotation(rotation: str) -> None:
    f = _frame(7)
    r = f.rotations(rotation).astype(np.float64)
    if rotation == "quat":
        m = rnp.quat_to_matrix(r)
    elif rotation == "rot6d":
        m = rnp.rot6d_to_matrix(r)
    elif rotation == "axis_angle":
        m = rnp.axis_angle_to_matrix(r)
    else:
        m = r.reshape(22, 3, 3)
    np.testing.assert_allclose(m, f.local_rot, atol=1e-5)


def test_rot6d_is_the_first_two_columns() -> None:
    f = _frame(3)
    r6 = f.rotations("rot6d")
    np.testing.assert_allclose(r6[:, :3], f.local_rot[:, :, 0], atol=1e-7)
    np.testing.assert_allclose(r6[:, 3:], f.local_rot[:, :, 1], atol=1e-7)


@pytest.mark.parametrize("version", [1, 2])
def test_layout_offsets_match_the_struct(version: int) -> None:
    f = _frame(1)
    opts = wire.StreamOptions("binary", "quat", True, binary_version=version)
    data = wire.encode_binary(f, opts, 99)
    layout = {x["name"]: x for x in wire.binary_layout("quat", True, version)["fields"]}
    assert struct.unpack_from("<q", data, layout["t_publish_ns"]["offset"])[0] == 99
    assert struct.unpack_from("<Q", data, layout["seq"]["offset"])[0] == 1
    joints = np.frombuffer(data, "<f4", 66, layout["joints"]["offset"]).reshape(22, 3)
    np.testing.assert_allclose(joints, f.joints)


def test_json_frame_decodes_to_the_same_arrays() -> None:
    f = _frame(11, app=77)
    opts = wire.StreamOptions("json", "matrix", True)
    text = wire.encode_json(f, opts, 6_000)
    msg = json.loads(text)
    assert {"seq", "t_capture_ns", "t_publish_ns", "root_translation", "rotations", "joints",
            "flags", "latency_ms"} <= set(msg)  # fmt: skip
    assert msg["latency_ms"]["total"] == pytest.approx(0.005)
    assert msg["stride"] == 1
    d = decode_message(text, "matrix")
    assert isinstance(d, wire.DecodedFrame) and d.stride == 1
    np.testing.assert_allclose(d.rotations, f.rotations("matrix"), atol=1e-6)
    assert d.t_capture_app_ns == 77


@pytest.mark.parametrize(
    "data, match",
    [
        (b"XXXX" + bytes(100), "not a pose frame: 104 bytes starting b'XXXX'"),
        (b"S2P3" + bytes(100), "not a pose frame.*reads S2P1 \\(version 1\\), S2P2"),
        (b"S2P1", "S2P1 frame of 4 bytes, its header needs 80"),
        (b"S2P2" + bytes(60), "S2P2 frame of 64 bytes, its header needs 84"),
        (b"S2P1" + bytes(200), "S2P1 frame with version 0"),
        (b"S2P2" + struct.pack("<H", 1) + bytes(200), "S2P2 frame with version 1"),
        (b"S2P1" + struct.pack("<H", 2) + bytes(200), "S2P1 frame with version 2"),
    ],
)
def test_malformed_binary_is_a_clear_error(data: bytes, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        wire.decode_binary(data)


def test_bad_options_name_the_accepted_values() -> None:
    with pytest.raises(ValueError, match="quat, rot6d, axis_angle, matrix"):
        wire.StreamOptions(rotation="euler")
    with pytest.raises(ValueError, match="json, binary"):
        wire.StreamOptions(format="xml")
    with pytest.raises(ValueError, match="max_rate"):
        wire.StreamOptions(max_rate=0)
    with pytest.raises(ValueError, match="binary_version must be 1 or 2, got 3"):
        wire.StreamOptions(binary_version=3)


def test_ingest_binary_and_json_round_trip() -> None:
    msg = ingest_wire.IngestMessage(
        123,
        [ingest_wire.IngestPose(Role.HEAD, (0.0, 1.6, 0.0), (0.0, 0.0, 0.0, 1.0), 5)],
    )
    back = ingest_wire.decode_binary(ingest_wire.encode_binary(msg))
    assert back.t_us == 123 and back.poses[0].role is Role.HEAD and back.poses[0].buttons == 5
    assert ingest_wire.decode_json(ingest_wire.encode_json(msg)).poses[0].position[1] == 1.6


@pytest.mark.parametrize(
    "text, match",
    [
        ("nope", "not JSON"),
        ('{"trackers": []}', "t_us"),
        (
            '{"t_us": 1, "trackers": [{"role": "tail", "position": [0,0,0], '
            '"orientation": [0,0,0,1]}]}',
            "tail",
        ),
        ('{"t_us": 1, "trackers": [{"role": "head", "position": [0,0]}]}', "orientation"),
    ],
)
def test_ingest_json_errors_name_the_problem(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ingest_wire.decode_json(text)


@given(seed=st.integers(0, 10_000))
def test_engine_conversions_in_the_protocol_doc(seed: int) -> None:
    """docs/protocol.md §6: the quaternion formulas equal the basis change B·R·Bᵀ."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    r = rnp.quat_to_matrix(q)
    x, y, z, w = q
    unity = np.diag([1.0, 1.0, -1.0])
    unreal = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for basis, q_engine in ((unity, [-x, -y, z, w]), (unreal, [-z, x, -y, w])):
        np.testing.assert_allclose(
            rnp.quat_to_matrix(np.array(q_engine)), basis @ r @ basis.T, atol=1e-9
        )
