"""Contract rigs for replay: the replay:// source itself, and the player driving each fake device
(HID, serial COBS/text, USB) from a recording while the REAL driver reads it.

`send(payloads)` turns the payloads into the samples a source would have recorded (device times
unwrapped, sensor → role), writes them to an MCAP file and starts the replay. A sensor id that is
not a role cannot be recorded, so these rigs do not carry the unknown-sensor fault.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

import replay.source  # noqa: F401  (registers replay://)
from drivers.base import ErrorKind, Role, TrackerSample, TrackerSource
from drivers.protocol import PosePayload
from drivers.registry import open_source
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.fake_serial import VirtualSerialPort
from replay.fake_usb import FakeUsbBackend, FakeUsbDevice
from replay.player import HidSink, Player, PlayerOptions, SerialSink, Sink, UsbSink
from replay.recorder import Recorder
from replay.schemas import SessionMeta
from tests.drivers.harness import FAST_RETRY, TEST_PID, TEST_VID, Rig

REPLAY_FAULTS = frozenset({ErrorKind.NAN, ErrorKind.SEQUENCE, ErrorKind.TIMESTAMP})


def write_recording(path: Path, payloads: Sequence[PosePayload]) -> None:
    with Recorder(path, SessionMeta("contract"), foxglove=False) as rec:
        for i, p in enumerate(payloads):
            rec.write_sample(
                TrackerSample(
                    role=Role(p.sensor),
                    t_host_ns=1_000_000_000 + i * 1_000_000,
                    position=np.array(p.position),
                    orientation=np.array(p.orientation),
                    t_device_us=p.device_time_us,
                    seq=p.seq,
                    buttons=p.buttons,
                    flags=p.flags,
                )
            )


class _Files:
    def __init__(self) -> None:
        self._tmp = tempfile.TemporaryDirectory(prefix="s2stream-replay-rig-")
        self._n = 0

    def next(self) -> Path:
        self._n += 1
        return Path(self._tmp.name) / f"take{self._n}.mcap"

    def cleanup(self) -> None:
        self._tmp.cleanup()


class ReplayRig:
    """replay://FILE on the recorded clock, unpaced."""

    name = "replay"
    faults = REPLAY_FAULTS

    def __init__(self) -> None:
        self.files = _Files()
        self.path = self.files.next()
        self.source: TrackerSource = open_source(f"replay://{self.path}?speed=0")

    async def open(self) -> None:
        pass  # the file exists only once `send` has written it

    async def send(self, payloads: Sequence[PosePayload]) -> None:
        write_recording(self.path, payloads)
        await self.source.open()

    async def close(self) -> None:
        await self.source.close()
        self.files.cleanup()


class PlayerRig:
    """Recording → Player → fake device → the real driver."""

    faults = REPLAY_FAULTS

    def __init__(self, kind: str) -> None:
        self.name = f"player-{kind}"
        self.files = _Files()
        self.players: list[Player] = []
        self.sink: Sink
        self.port: VirtualSerialPort | None = None
        if kind == "hid":
            self.device: FakeHidDevice | FakeUsbDevice = FakeHidDevice(TEST_VID, TEST_PID)
            url = f"hid://{TEST_VID:04x}:{TEST_PID:04x}?{FAST_RETRY}"
            self.source = open_source(url, hid_module=FakeHidApi([self.device]))
            self.sink = HidSink(self.device)
        elif kind == "usb":
            self.device = FakeUsbDevice(TEST_VID, TEST_PID)
            url = f"usb://{TEST_VID:04x}:{TEST_PID:04x}?{FAST_RETRY}"
            self.source = open_source(url, usb_backend=FakeUsbBackend([self.device]))
            self.sink = UsbSink(self.device)
        else:
            protocol = kind.removeprefix("serial-")
            self.port = VirtualSerialPort()
            self.source = open_source(f"serial://{self.port.path}?protocol={protocol}&{FAST_RETRY}")
            self.protocol = protocol

    async def open(self) -> None:
        await self.source.open()

    async def send(self, payloads: Sequence[PosePayload]) -> None:
        path = self.files.next()
        write_recording(path, payloads)
        if self.port is not None:  # a fresh pty after a replug: bind the sink now
            assert self.port.pty is not None
            self.sink = SerialSink(self.port.pty, self.protocol)
        self.players.append(Player(path, self.sink, PlayerOptions(speed=0)).start())

    def unplug(self) -> None:
        (self.port or self.device).unplug()

    def replug(self) -> None:
        (self.port or self.device).replug()

    async def close(self) -> None:
        await self.source.close()
        for p in self.players:
            p.stop()
        if self.port is not None:
            self.port.close()
        for p in self.players:
            p.join(5)
        self.files.cleanup()


REPLAY_RIGS: dict[str, Callable[[], Rig]] = {
    "replay": ReplayRig,
    "player-hid": lambda: PlayerRig("hid"),
    "player-serial-cobs": lambda: PlayerRig("serial-cobs"),
    "player-serial-text": lambda: PlayerRig("serial-text"),
    "player-usb": lambda: PlayerRig("usb"),
}
