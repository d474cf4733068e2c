"""Rigs: each source kind wired to its fake device, driven through the same small interface.

A rig owns a real source (built by `drivers.registry.open_source`) and the fake below it:

    rig = RIG_FACTORIES["hid"]()
    await rig.open()
    await rig.send(payloads)           # deliver these payloads in order, as the device would
    samples = await take(rig.source, n)
    await rig.close()

`send` is called once per test with everything the device is to deliver, so a rig that needs all
its input up front (e.g. a replay file) fits too. `faults` lists the payload-level faults the rig
can carry. Optional: `send_wire` injects raw wire bytes/reports (fuzz tests); `unplug()` and
`replug()` emulate hot-plug (the contract's hot-plug test skips rigs without them; such rigs may
be sent to again after a replug).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Sequence
from typing import Protocol

from drivers.base import ErrorKind, TrackerSample, TrackerSource
from drivers.ingest import IngestSource
from drivers.protocol import PosePayload, pack_pose
from drivers.registry import open_source
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.fake_serial import VirtualSerialPort, encode_stream
from replay.fake_usb import FakeUsbBackend, FakeUsbDevice

# pid.codes test ids with no shipped profile: sources use the default role map and transform.
TEST_VID, TEST_PID = 0x1209, 0x0001
FAST_RETRY = "backoff=0.001&backoff_cap=0.005"
PAYLOAD_FAULTS = frozenset(
    {ErrorKind.NAN, ErrorKind.SEQUENCE, ErrorKind.TIMESTAMP, ErrorKind.UNKNOWN_SENSOR}
)
TAKE_TIMEOUT_S = 10.0  # generous: only a broken source ever waits this long


class Rig(Protocol):
    name: str
    faults: frozenset[ErrorKind]
    source: TrackerSource

    async def open(self) -> None: ...
    async def send(self, payloads: Sequence[PosePayload]) -> None: ...
    async def close(self) -> None: ...


def pose(
    seq: int,
    t_us: int,
    sensor: int = 0,
    position: tuple[float, float, float] = (0.1, 1.6, -0.2),
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    buttons: int = 0,
) -> PosePayload:
    """A payload with an absolute (unwrapped) device time; wire rigs wrap it at 2**32."""
    return PosePayload(t_us, seq % 256, sensor, 0, position, orientation, buttons)


async def take(
    source: TrackerSource, n: int, timeout_s: float = TAKE_TIMEOUT_S
) -> list[TrackerSample]:
    """The next `n` samples, failing (not hanging) if they do not come."""
    it = aiter(source)
    out: list[TrackerSample] = []
    async with asyncio.timeout(timeout_s):
        while len(out) < n:
            out.append(await anext(it))
    return out


async def drain_until(
    source: TrackerSource, done: Callable[[TrackerSample], bool], limit: int = 100_000
) -> list[TrackerSample]:
    """Samples up to and including the first one for which `done` is true."""
    it = aiter(source)
    out: list[TrackerSample] = []
    async with asyncio.timeout(TAKE_TIMEOUT_S):
        while len(out) < limit:
            sample = await anext(it)
            out.append(sample)
            if done(sample):
                return out
    raise AssertionError(f"no final sample within {limit} samples")


async def eventually(condition: Callable[[], bool], timeout_s: float = TAKE_TIMEOUT_S) -> None:
    """Yield to the loop (and the sources' worker threads) until `condition()` holds."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.001)


class HidRig:
    name = "hid"
    faults = PAYLOAD_FAULTS

    def __init__(self) -> None:
        self.device = FakeHidDevice(TEST_VID, TEST_PID, serial="RIG1")
        self.api = FakeHidApi([self.device])
        url = f"hid://{TEST_VID:04x}:{TEST_PID:04x}?{FAST_RETRY}"
        self.source = open_source(url, hid_module=self.api)

    async def open(self) -> None:
        await self.source.open()

    async def send(self, payloads: Sequence[PosePayload]) -> None:
        for p in payloads:
            self.device.push_payload(pack_pose(p))

    def send_wire(self, reports: Sequence[bytes]) -> None:
        for r in reports:
            self.device.push_report(r)

    def unplug(self) -> None:
        self.device.unplug()

    def replug(self) -> None:
        self.device.replug()

    async def close(self) -> None:
        await self.source.close()


class SerialRig:
    faults = PAYLOAD_FAULTS

    def __init__(self, protocol: str) -> None:
        self.name = f"serial-{protocol}"
        self.protocol = protocol
        self.port = VirtualSerialPort()
        self.source = open_source(f"serial://{self.port.path}?protocol={protocol}&{FAST_RETRY}")
        self._writers: list[threading.Thread] = []

    async def open(self) -> None:
        await self.source.open()

    async def send(self, payloads: Sequence[PosePayload]) -> None:
        self.send_wire([encode_stream(payloads, self.protocol)])

    def send_wire(self, chunks: Sequence[bytes]) -> None:
        # A thread, since the pty blocks the writer once its ~4 KiB buffer is full.
        self._writers.append(self.port.write_in_background(b"".join(chunks)))

    def unplug(self) -> None:
        self.port.unplug()

    def replug(self) -> None:
        self.port.replug()

    async def close(self) -> None:
        await self.source.close()
        self.port.close()
        for w in self._writers:
            w.join(timeout=5)


class UsbRig:
    name = "usb"
    faults = PAYLOAD_FAULTS

    def __init__(self) -> None:
        self.device = FakeUsbDevice(TEST_VID, TEST_PID, serial="RIGUSB")
        self.backend = FakeUsbBackend([self.device])
        url = f"usb://{TEST_VID:04x}:{TEST_PID:04x}?{FAST_RETRY}"
        self.source = open_source(url, usb_backend=self.backend)

    async def open(self) -> None:
        await self.source.open()

    async def send(self, payloads: Sequence[PosePayload]) -> None:
        self.send_wire([pack_pose(p) for p in payloads])

    def send_wire(self, transfers: Sequence[bytes]) -> None:
        for t in transfers:
            self.device.push_transfer(t)

    def unplug(self) -> None:
        self.device.unplug()

    def replug(self) -> None:
        self.device.replug()

    async def close(self) -> None:
        await self.source.close()


class IngestRig:
    """The service's side of the network ingest: decoded poses pushed into the source."""

    name = "ingest"
    faults = PAYLOAD_FAULTS

    def __init__(self) -> None:
        source = open_source("ingest:rig")
        assert isinstance(source, IngestSource)
        self.source: IngestSource = source

    async def open(self) -> None:
        await self.source.open()

    async def send(self, payloads: Sequence[PosePayload]) -> None:
        for p in payloads:
            self.source.push(
                p.sensor,
                p.position,
                p.orientation,
                t_device_us=p.device_time_us,
                seq=p.seq,
                buttons=p.buttons,
            )

    def unplug(self) -> None:
        self.source.client_disconnected("app closed its socket")

    def replug(self) -> None:
        self.source.client_connected()

    async def close(self) -> None:
        await self.source.close()


RIG_FACTORIES: dict[str, Callable[[], Rig]] = {
    "hid": HidRig,
    "serial-cobs": lambda: SerialRig("cobs"),
    "serial-text": lambda: SerialRig("text"),
    "usb": UsbRig,
    "ingest": IngestRig,
}
