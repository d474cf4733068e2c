"""Recorder: channels and schemas, round trip of every record kind, flushing, write failures."""

from __future__ import annotations

import errno
import io
import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from replay_streams import session_stream

from drivers.assembler import FrameAssembler
from drivers.base import TrackerSample
from replay import schemas as sc
from replay.reader import read_recording
from replay.recorder import Recorder, RecorderState

META = sc.SessionMeta(
    "9.9.9",
    source_url="hid://1209:0007",
    config={"fps": 30},
    calibration={"identity": True},
    scene_hash="abc",
    checkpoint_hash="def",
)


def pose(seq: int) -> sc.PoseRecord:
    rng = np.random.default_rng(seq)
    q = rng.normal(size=(22, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    joints = rng.normal(size=(22, 3))
    return sc.PoseRecord(
        seq, 100 + seq, 200 + seq, rng.normal(size=3), q, joints, 1, {"model": 3.5}
    )


def record_session(path: Path) -> tuple[list[TrackerSample], list]:
    asm, frames, samples = FrameAssembler(), [], []
    with Recorder(path, META) as rec:
        for item in session_stream(1.0):
            assert isinstance(item, TrackerSample)
            rec.write_sample(item)
            samples.append(item)
            for f in asm.push(item):
                rec.write_frame(f)
                frames.append(f)
        for k in range(3):
            rec.write_pose(pose(k))
            rec.write_ground_truth(pose(10 + k))
    assert rec.status.state is RecorderState.CLOSED
    return samples, frames


def test_round_trip_of_every_record_kind(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    samples, frames = record_session(path)
    rec = read_recording(path)
    assert rec.complete and rec.error is None
    assert rec.session == META
    assert len(rec.samples) == len(samples) and len(rec.frames) == len(frames) > 20
    for a, b in zip(rec.samples, samples, strict=True):
        assert (a.role, a.t_host_ns, a.t_device_us, a.seq, a.device_id) == (
            b.role,
            b.t_host_ns,
            b.t_device_us,
            b.seq,
            b.device_id,
        )
        assert np.array_equal(a.position, b.position) and np.array_equal(
            a.orientation, b.orientation
        )
    for a, b in zip(rec.frames, frames, strict=True):
        assert a.positions.tobytes() == b.positions.tobytes()
        assert a.orientations.tobytes() == b.orientations.tobytes()
        assert (a.index, a.t_capture_ns, a.t_assembled_ns, a.valid) == (
            b.index,
            b.t_capture_ns,
            b.t_assembled_ns,
            b.valid,
        )
    assert [p.seq for p in rec.poses] == [0, 1, 2]
    assert [p.seq for p in rec.ground_truth] == [10, 11, 12]
    p0 = pose(0)
    assert rec.poses[0].rotations.tobytes() == p0.rotations.tobytes()
    assert rec.poses[0].joints is not None and np.array_equal(rec.poses[0].joints, p0.joints)
    assert rec.poses[0].latency_ms == {"model": 3.5}


def test_foxglove_channels_use_well_known_schemas(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    record_session(path)
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert by_topic["/foxglove/trackers"].name == "foxglove.PosesInFrame"
        assert by_topic["/foxglove/skeleton"].name == "foxglove.FrameTransforms"
        assert all(json.loads(s.data)["type"] == "object" for s in summary.schemas.values())
        assert summary.statistics is not None and summary.statistics.chunk_count >= 1
        msgs = {}
        for _schema, channel, message in reader.iter_messages(
            topics=["/foxglove/skeleton", "/foxglove/trackers"]
        ):
            msgs.setdefault(channel.topic, json.loads(message.data))
    tf = msgs["/foxglove/skeleton"]["transforms"]
    assert len(tf) == 22 and tf[0]["parent_frame_id"] == "world"
    assert tf[15]["child_frame_id"] == "head" and tf[15]["parent_frame_id"] == "neck"
    poses = msgs["/foxglove/trackers"]["poses"]
    assert len(poses) == 3 and set(poses[0]["orientation"]) == {"x", "y", "z", "w"}


def test_disk_full_at_start_stops_with_a_clear_status() -> None:
    rec = Recorder("/dev/full", META)  # every write to /dev/full fails with ENOSPC
    rec.write_pose(pose(0))
    status = rec.close()
    assert status.state is RecorderState.FAILED
    assert status.error is not None and "disk full" in status.error and "/dev/full" in status.error
    assert status.dropped == 2  # the pose and its Foxglove skeleton


class FillingDisk(io.BytesIO):
    """A stream that runs out of space after `limit` bytes, like a filling disk."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit = limit

    def write(self, b) -> int:  # type: ignore[no-untyped-def, override]
        if self.tell() + len(b) > self.limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(b)


def test_disk_full_mid_recording_never_raises_and_stops_writing() -> None:
    stream = FillingDisk(60_000)
    rec = Recorder(stream, META, chunk_size=4096)
    for item in session_stream(2.0):
        assert isinstance(item, TrackerSample)
        rec.write_sample(item)  # must not raise once the disk is full
    assert rec.status.state is RecorderState.FAILED
    assert rec.status.dropped > 0 and "disk full" in (rec.status.error or "")
    assert rec.close().state is RecorderState.FAILED


def test_flush_closes_the_open_chunk(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    rec = Recorder(path, META, flush_interval_s=3600)
    items = [x for x in session_stream(0.2) if isinstance(x, TrackerSample)]
    for s in items:
        rec.write_sample(s)
    before = read_recording(path)
    rec.flush()
    after = read_recording(path)
    rec.close()
    assert len(before.samples) == 0 and not before.complete
    assert len(after.samples) == len(items) and not after.complete
    assert rec.status.chunks == 1


def test_a_later_calibration_replaces_the_session_one(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    with Recorder(path, META) as rec:
        rec.write_calibration({"floor_y": 0.25})
    rec2 = read_recording(path)
    assert rec2.session is not None and rec2.session.calibration == {"floor_y": 0.25}
    assert rec2.session.scene_hash == "abc"
