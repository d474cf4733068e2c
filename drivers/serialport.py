"""Serial trackers through pyserial: COBS+CRC binary frames or ``$POSE`` text lines.

Named `serialport` so it never shadows pyserial's `serial` package. The port is opened with
`serial.serial_for_url`, so a device path (/dev/ttyUSB0, COM3, a pty) and pyserial URLs work.
The deframers resynchronise after garbage; faults are counted by kind, never raised.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from drivers.base import SourceInfo, TrackerSample
from drivers.device import DeviceSource, SourceOptions
from drivers.protocol import (
    FrameDeframer,
    LineDeframer,
    PosePayload,
    ProtocolError,
    unpack_pose,
)

PROTOCOLS = ("cobs", "text")
DEFAULT_BAUD = 921_600
READ_CHUNK = 4096


def _pyserial() -> Any:
    return importlib.import_module("serial")


class SerialSource(DeviceSource):
    def __init__(
        self,
        port: str,
        *,
        baud: int = DEFAULT_BAUD,
        protocol: str = "cobs",
        url: str = "",
        options: SourceOptions | None = None,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown serial protocol {protocol!r}; accepted: cobs, text")
        if baud <= 0:
            raise ValueError(f"serial baud must be positive, got {baud}")
        info = SourceInfo("serial", url or f"serial://{port}?protocol={protocol}", {"port": port})
        super().__init__(info, options or SourceOptions())
        self.port, self.baud, self.protocol = port, baud, protocol
        self._ser: Any = None
        self._frames = FrameDeframer()
        self._lines = LineDeframer()

    def _connect(self) -> None:
        serial = _pyserial()
        try:
            self._ser = serial.serial_for_url(
                self.port, baudrate=self.baud, timeout=self.options.read_timeout_s
            )
        except (serial.SerialException, ValueError) as exc:
            raise OSError(f"cannot open serial port {self.port!r}: {exc}") from None
        self._frames, self._lines = FrameDeframer(), LineDeframer()  # drop half-read frames

    def _disconnect(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            ser.close()

    def _read(self) -> bytes | None:
        if self._ser is None:
            raise OSError("serial port not open")
        # At least one byte (waits up to the timeout), then whatever else is already buffered.
        data = self._ser.read(1)
        if not data:
            return None
        waiting = self._ser.in_waiting
        if waiting:
            data += self._ser.read(min(waiting, READ_CHUNK))
        return bytes(data)

    def _decode(self, data: bytes, t_host_ns: int) -> list[TrackerSample]:
        out: list[TrackerSample] = []
        for item in self._payloads(data):
            if isinstance(item, ProtocolError):
                self._validator.protocol_fault(item)
                continue
            sample = self._validator.accept(item, t_host_ns)
            if sample is not None:
                out.append(sample)
        return out

    def _payloads(self, data: bytes) -> list[PosePayload | ProtocolError]:
        if self.protocol == "text":
            return self._lines.feed(data)
        # decode_frame has checked the payload length, so unpack_pose cannot fail here.
        return [
            item if isinstance(item, ProtocolError) else unpack_pose(item)
            for item in self._frames.feed(data)
        ]


@dataclass(frozen=True)
class SerialPortInfo:
    device: str
    description: str
    vid: int | None
    pid: int | None
    serial: str


def enumerate_serial() -> list[SerialPortInfo]:
    list_ports = importlib.import_module("serial.tools.list_ports")
    return [
        SerialPortInfo(p.device, p.description or "", p.vid, p.pid, p.serial_number or "")
        for p in list_ports.comports()
    ]
