"""Shared machinery of the hardware sources (HID, serial, USB): blocking reads in a worker thread,
disconnect detection, reconnect with exponential back-off (hot-plug).

A subclass implements four blocking hooks, each run off the event loop via `asyncio.to_thread`:
`_connect()` (raise OSError when the device is absent), `_read()` (bytes, or None on a timeout;
raise OSError on a disconnect), `_disconnect()`, and `_decode(data, t_host_ns)`. An I/O lock keeps
`close()` from tearing the handle down under an in-flight read; reads time out quickly so close is
prompt.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from abc import abstractmethod
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field

from drivers.base import ErrorKind, Role, SourceInfo, TrackerSample, TrackerSource
from drivers.transforms import SourceTransform
from drivers.validate import SampleValidator, ValidatorConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Backoff:
    """Reconnect delays: base, base·factor, … capped at `cap_s`."""

    base_s: float = 0.1
    cap_s: float = 5.0
    factor: float = 2.0

    def __post_init__(self) -> None:
        if not (0 <= self.base_s <= self.cap_s) or self.factor < 1:
            raise ValueError(f"bad back-off {self}: need 0 <= base <= cap and factor >= 1")

    def delay(self, attempt: int) -> float:
        return min(self.cap_s, self.base_s * self.factor**attempt)


@dataclass(frozen=True)
class SourceOptions:
    """What every source is configured with (from its profile and URL)."""

    role_map: Mapping[int, Role] | None = None  # None: 0 head, 1 left, 2 right
    transform: SourceTransform = field(default_factory=SourceTransform)
    backoff: Backoff = field(default_factory=Backoff)
    checks: ValidatorConfig = field(default_factory=ValidatorConfig)
    read_timeout_s: float = 0.05  # bounds how long close() waits for an in-flight read


def make_validator(source: TrackerSource, options: SourceOptions) -> SampleValidator:
    return SampleValidator(
        source.status,
        role_map=options.role_map,
        transform=options.transform,
        device_id=source.info.url,
        config=options.checks,
        logger=logging.getLogger(f"drivers.{source.info.kind}"),
    )


class DeviceSource(TrackerSource):
    """A hardware source read in a worker thread; subclasses supply the blocking hooks."""

    def __init__(self, info: SourceInfo, options: SourceOptions) -> None:
        super().__init__(info)
        self.options = options
        self._validator = make_validator(self, options)
        self._backoff = options.backoff
        self._io_lock = threading.Lock()
        self._closed = True

    @property
    def validator(self) -> SampleValidator:
        """Its checks and transform (set `validator.transform` to change the scene transform)."""
        return self._validator

    # --- blocking hooks -------------------------------------------------------------------------

    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    @abstractmethod
    def _read(self) -> bytes | None: ...

    @abstractmethod
    def _decode(self, data: bytes, t_host_ns: int) -> list[TrackerSample]: ...

    # --- TrackerSource ---------------------------------------------------------------------------

    async def _open(self) -> None:
        """First connection: failure raises (a clear OSError) instead of retrying silently."""
        if not self._closed:
            return  # already open
        await asyncio.to_thread(self._locked_connect)
        self._closed = False
        self._status.connected = True

    async def _close(self) -> None:
        self._closed = True
        await asyncio.to_thread(self._locked_disconnect)

    async def _samples(self) -> AsyncIterator[TrackerSample]:
        while not self._closed:
            if not self._status.connected:
                await self._reconnect()
                continue
            try:
                chunk = await asyncio.to_thread(self._timed_read)
            except (OSError, ValueError) as exc:  # hidapi raises ValueError on a dead handle
                await self._lost(exc)
                continue
            if chunk is None:
                continue
            for sample in self._decode(*chunk):
                yield sample

    # --- internals -------------------------------------------------------------------------------

    def _timed_read(self) -> tuple[bytes, int] | None:
        with self._io_lock:
            if self._closed or not self._status.connected:
                return None
            data = self._read()
            received_ns = time.monotonic_ns()
        return None if data is None else (data, received_ns)

    def _locked_connect(self) -> None:
        with self._io_lock:
            self._connect()

    def _locked_disconnect(self) -> None:
        with self._io_lock:
            try:
                self._disconnect()
            except OSError as exc:  # closing a vanished device may fail; it is gone either way
                log.debug("%s: error while closing: %s", self.info.url, exc)

    async def _lost(self, exc: Exception) -> None:
        if self._closed:
            return
        self._status.connected = False
        self._validator.fault(ErrorKind.DISCONNECT, f"device lost: {exc}")
        await asyncio.to_thread(self._locked_disconnect)

    async def _reconnect(self) -> None:
        attempt = 0
        while not self._closed:
            await asyncio.sleep(self._backoff.delay(attempt))
            if self._closed:
                return
            try:
                await asyncio.to_thread(self._locked_connect)
            except OSError as exc:
                self._status.last_error = f"reconnect failed: {exc}"
                attempt += 1
                continue
            self._validator.reset()  # a replugged device may have restarted its clock and seqs
            self._status.connected = True
            self._status.reconnects += 1
            log.info("%s: reconnected after %d attempt(s)", self.info.url, attempt + 1)
            return
