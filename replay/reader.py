"""Reading s2stream MCAP recordings, including files cut short by a crash.

The file is read front to back with mcap's `StreamReader` (chunk CRCs checked), which needs no
summary section: a file whose writer was killed yields every complete chunk and then raises
`EndOfFile` (or a short struct read), which we turn into `complete=False`; a CRC mismatch also
ends the readable part. Messages therefore always come out as a prefix of what was written.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from drivers.assembler import AssembledFrame, Tick
from drivers.base import TrackerSample
from replay import schemas as sc

_MAGIC_SIZE = 8


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    log_time: int
    sequence: int
    data: dict[str, Any]


class RecordingReader:
    """Iterates the messages of one recording in file (= write) order.

    After iteration, `complete` says whether the file ended with a footer and `error` says why
    not; `metadata` holds the metadata records seen (name → key/values).
    """

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"recording {self.path} does not exist")
        self._topics = None if topics is None else set(topics)
        self.metadata: dict[str, dict[str, str]] = {}
        self.complete = False
        self.error: str | None = None
        self.messages = 0

    def __iter__(self) -> Iterator[RecordedMessage]:
        channels: dict[int, Channel] = {}
        self.complete, self.error, self.messages = False, None, 0
        size = self.path.stat().st_size
        if size < _MAGIC_SIZE:
            raise ValueError(f"{self.path}: not an MCAP file (only {size} bytes)")
        with self.path.open("rb") as fh:
            reader = StreamReader(fh, validate_crcs=True)
            records = iter(reader.records)
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    self.complete = True
                    return
                except InvalidMagic:
                    if self.messages or channels:
                        self.error = "bad magic where the footer should end the file"
                        return
                    raise ValueError(f"{self.path}: not an MCAP file (bad magic)") from None
                except (McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
                    # A short read at the end (EndOfFile or a short struct) is a cut-off file;
                    # a CRC mismatch is corruption. Either way everything before it is good.
                    at_end = fh.tell() >= size
                    kind = "file ends mid-record" if at_end else "corrupt data"
                    self.error = f"{kind} after message {self.messages} ({type(exc).__name__})"
                    return
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    self.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Message):
                    msg = self._decode(rec, channels)
                    if msg is not None:
                        yield msg

    def _decode(self, rec: Message, channels: dict[int, Channel]) -> RecordedMessage | None:
        channel = channels.get(rec.channel_id)
        if channel is None:
            raise ValueError(f"{self.path}: message {self.messages} on unknown channel")
        self.messages += 1
        if self._topics is not None and channel.topic not in self._topics:
            return None
        try:
            data = json.loads(rec.data)
        except ValueError as exc:
            raise ValueError(
                f"{self.path}: message {self.messages - 1} on {channel.topic}: bad JSON ({exc})"
            ) from None
        return RecordedMessage(channel.topic, rec.log_time, rec.sequence, data)

    def session(self) -> sc.SessionMeta | None:
        """The session record, its calibration replaced by the newest one made during it."""
        meta = self.metadata.get(sc.SESSION_METADATA)
        if meta is None:
            return None
        session = sc.SessionMeta.from_metadata(meta, str(self.path))
        later = self.metadata.get(sc.CALIBRATION_METADATA)
        if later is not None:
            try:
                session.calibration = json.loads(later["calibration"])
            except (KeyError, ValueError) as exc:
                raise ValueError(f"{self.path}: bad calibration record ({exc!r})") from None
        return session


def _where(path: Path, m: RecordedMessage) -> str:
    return f"{path}: {m.topic} message seq {m.sequence}"


def iter_inputs(path: str | Path) -> Iterator[TrackerSample | Tick]:
    """The assembler's inputs in recorded order: raw samples and the ticks that emitted frames."""
    reader = RecordingReader(path, topics=(sc.SAMPLES.topic, sc.TICKS.topic))
    for m in reader:
        if m.topic == sc.SAMPLES.topic:
            yield sc.sample_from_json(m.data, _where(reader.path, m))
        else:
            yield sc.tick_from_json(m.data, _where(reader.path, m))


@dataclass
class Recording:
    """A whole recording in memory (tests, converters, evaluation)."""

    path: Path
    session: sc.SessionMeta | None
    metadata: dict[str, dict[str, str]]
    inputs: list[TrackerSample | Tick] = field(default_factory=list)
    frames: list[AssembledFrame] = field(default_factory=list)
    poses: list[sc.PoseRecord] = field(default_factory=list)
    ground_truth: list[sc.PoseRecord] = field(default_factory=list)
    complete: bool = False
    error: str | None = None
    messages: int = 0

    @property
    def samples(self) -> list[TrackerSample]:
        return [x for x in self.inputs if isinstance(x, TrackerSample)]


def read_recording(path: str | Path) -> Recording:
    ours = (sc.SAMPLES, sc.TICKS, sc.FRAMES, sc.POSES, sc.GROUND_TRUTH)
    reader = RecordingReader(path, topics=[c.topic for c in ours])
    rec = Recording(Path(path), None, {})
    for m in reader:
        where = _where(reader.path, m)
        if m.topic == sc.SAMPLES.topic:
            rec.inputs.append(sc.sample_from_json(m.data, where))
        elif m.topic == sc.TICKS.topic:
            rec.inputs.append(sc.tick_from_json(m.data, where))
        elif m.topic == sc.FRAMES.topic:
            rec.frames.append(sc.frame_from_json(m.data, where))
        elif m.topic == sc.POSES.topic:
            rec.poses.append(sc.pose_from_json(m.data, where))
        else:
            rec.ground_truth.append(sc.pose_from_json(m.data, where))
    rec.metadata, rec.session = reader.metadata, reader.session()
    rec.complete, rec.error, rec.messages = reader.complete, reader.error, reader.messages
    return rec
