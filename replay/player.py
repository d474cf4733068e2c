"""`Player`: plays a recording's raw samples into a fake device, for the REAL driver to read.

Each sample becomes the wire payload the tracker would have sent (device time mod 2³², seq,
sensor id from the role, position, quaternion, buttons) and goes to a sink: a fake hidapi device
(input report 1), a pty (COBS frames or `$POSE` lines), or a fake pyusb device (one interrupt
transfer). Pacing follows the recorded receive times at `speed` (0 = as fast as the sink takes
them), optionally looped. Perturbations (`jitter_ms` on the pacing, `drop` probability) come
from a seeded generator, so the payloads sent are a pure function of (recording, options, seed).

Samples are recorded in the world frame after their source's transform: read them back with the
identity transform (the default for test VID/PIDs) or they are transformed twice.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from drivers.base import Role, TrackerSample
from drivers.protocol import PosePayload, pack_pose
from replay.fake_hid import FakeHidDevice
from replay.fake_serial import encode_stream
from replay.fake_usb import FakeUsbDevice
from replay.passes import PassShifter, to_payload
from replay.reader import iter_inputs


class Sink(Protocol):
    def send(self, payload: PosePayload) -> None: ...


class HidSink:
    def __init__(self, device: FakeHidDevice) -> None:
        self.device = device

    def send(self, payload: PosePayload) -> None:
        self.device.push_payload(pack_pose(payload))


class UsbSink:
    def __init__(self, device: FakeUsbDevice) -> None:
        self.device = device

    def send(self, payload: PosePayload) -> None:
        self.device.push_transfer(pack_pose(payload))


class _Writable(Protocol):
    def write(self, data: bytes) -> None: ...


class SerialSink:
    """Writes to a pty master (`PtyPair` or `VirtualSerialPort`); blocks when the pty is full."""

    def __init__(self, port: _Writable, protocol: str = "cobs") -> None:
        encode_stream([], protocol)  # ValueError naming the accepted protocols
        self.port, self.protocol = port, protocol

    def send(self, payload: PosePayload) -> None:
        self.port.write(encode_stream([payload], self.protocol))


@dataclass(frozen=True)
class PlayerOptions:
    speed: float = 1.0
    loop: bool = False
    seed: int = 0
    jitter_ms: float = 0.0
    drop: float = 0.0
    sensor_of: Mapping[Role, int] | None = None  # role → wire sensor id (default: the role value)

    def __post_init__(self) -> None:
        if self.speed < 0 or self.jitter_ms < 0 or not 0 <= self.drop < 1:
            raise ValueError(f"bad player options {self}: need speed, jitter ≥ 0, 0 ≤ drop < 1")


class Player:
    """Plays `path` into `sink` on a background thread (`start`/`stop`/`join`) or inline (`run`)."""

    def __init__(self, path: str | Path, sink: Sink, options: PlayerOptions | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"recording {self.path} does not exist")
        self.sink = sink
        self.options = options or PlayerOptions()
        self.sent = 0
        self.dropped = 0
        self.passes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    def payloads(self) -> Iterator[tuple[int, PosePayload]]:
        """(due time in ns from the start, payload) — deterministic for the options and seed."""
        opts = self.options
        rng = np.random.default_rng(opts.seed)
        own_seq: dict[Role, int] = {}
        looper = PassShifter()
        t0: int | None = None
        while True:
            first = last = None
            for item in iter_inputs(self.path):
                if not isinstance(item, TrackerSample):
                    continue
                first = item.t_host_ns if first is None else first
                last = item.t_host_ns
                s = looper.apply(item)
                assert isinstance(s, TrackerSample)
                t0 = s.t_host_ns if t0 is None else t0
                jitter = rng.uniform(0.0, opts.jitter_ms * 1e6) if opts.jitter_ms else 0.0
                if opts.drop and rng.random() < opts.drop:
                    self.dropped += 1
                    continue
                seq = s.seq if s.seq is not None else own_seq.get(s.role, -1) + 1
                own_seq[s.role] = seq
                sensor = int(s.role) if opts.sensor_of is None else opts.sensor_of[s.role]
                due = (s.t_host_ns - t0) / opts.speed + jitter if opts.speed > 0 else 0.0
                yield int(due), to_payload(s, sensor, seq)
            self.passes += 1
            if not opts.loop or first is None or last is None:
                return
            looper.new_pass(last - first)

    def run(self) -> None:
        """Play to the end (or until `stop()`), pacing on the monotonic clock."""
        start = time.monotonic_ns()
        for due, payload in self.payloads():
            if self._stop.is_set():
                return
            wait = start + due - time.monotonic_ns()
            if wait > 0 and self._stop.wait(wait / 1e9):
                return
            self.sink.send(payload)
            self.sent += 1

    def start(self) -> Player:
        self._thread = threading.Thread(target=self._run_safely, name="replay-player", daemon=True)
        self._thread.start()
        return self

    def _run_safely(self) -> None:
        try:
            self.run()
        except (OSError, ValueError) as exc:  # a sink that went away (pty closed, unplugged)
            self.error = exc

    def stop(self) -> None:
        self._stop.set()

    @property
    def finished(self) -> bool:
        """Started and done: every payload it will ever send is in the sink (or it failed)."""
        return self._thread is not None and not self._thread.is_alive()

    def join(self, timeout_s: float | None = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout_s)
            return not self._thread.is_alive()
        return True
