"""One OSC destination over UDP: the socket, the rate limit, the counters and the log lines.

The socket is non-blocking and connected, so sending never waits on the event loop and an
absent receiver shows up: the kernel turns the receiver's ICMP "port unreachable" into an error
on a later send (`ConnectionRefusedError`). Errors are counted, not raised, and logged once per
change between sending and failing.
"""

from __future__ import annotations

import logging
import socket
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from service.responses import OutputStatus
from service.schemas import OutputSpec
from service.wire import PublishedFrame

log = logging.getLogger(__name__)
# An absent receiver fails only every other send (the ICMP answer to one send fails the next),
# so one good send proves nothing: recovery is this many in a row (a second at 30 Hz).
RECOVER_SENDS = 30


@dataclass
class OutputStats:
    frames_sent: int = 0
    frames_skipped_rate: int = 0
    send_errors: int = 0  # frames whose send failed
    last_error: str | None = None


class RateLimit:
    """At most `rate_hz` frames per second of the frames' own capture times.

    Stream time, not arrival time: a model window publishes its frames in one burst, and a
    wall-clock limit would keep only the first of them. A frame may be up to half an interval
    early (the generic cell rate algorithm with that tolerance), so a limit equal to the stream
    rate keeps every frame despite the jitter of the capture times.
    """

    def __init__(self, rate_hz: float) -> None:
        self.interval_ns = int(1e9 / rate_hz)
        self._due_ns: int | None = None

    def admit(self, t_ns: int) -> bool:
        due = t_ns if self._due_ns is None else self._due_ns
        if t_ns < due - self.interval_ns // 2:
            return False
        self._due_ns = max(due, t_ns) + self.interval_ns
        return True


class OscOutput(ABC):
    kind: ClassVar[str]

    def __init__(
        self, spec: OutputSpec, family: int, address: Any, stats: OutputStats | None = None
    ) -> None:
        self.spec = spec
        self.stats = stats or OutputStats()
        self.session_id: str | None = None  # for log records
        self.opened_s = time.monotonic()
        self._limit = RateLimit(spec.rate_hz)
        self._failing = False
        self._good_run = 0
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.connect(address)
        except OSError:
            self._sock.close()
            raise

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.kind, self.spec.host, self.spec.port)

    @property
    def destination(self) -> str:
        host = self.spec.host
        return f"[{host}]:{self.spec.port}" if ":" in host else f"{host}:{self.spec.port}"

    @abstractmethod
    def datagrams(self, frame: PublishedFrame) -> list[bytes]:
        """The OSC packets that carry one frame."""

    def send(self, frames: list[PublishedFrame]) -> None:
        """Send what the rate limit admits of one model window's frames (on the loop)."""
        if not self.spec.enabled:
            return
        for f in frames:
            if not self._limit.admit(f.t_capture_ns or time.monotonic_ns()):
                self.stats.frames_skipped_rate += 1
                continue
            try:
                for packet in self.datagrams(f):
                    self._sock.send(packet)
            except OSError as exc:
                self._failed(exc)
            else:
                self.stats.frames_sent += 1
                self._sent()

    def _failed(self, exc: OSError) -> None:
        self.stats.send_errors += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"
        self._good_run = 0
        if not self._failing:
            self._failing = True
            log.warning(
                "%s output to %s cannot send (%s); counting errors until it recovers",
                self.kind,
                self.destination,
                self.stats.last_error,
                extra={"session_id": self.session_id},
            )

    def _sent(self) -> None:
        if not self._failing:
            return
        self._good_run += 1
        if self._good_run >= RECOVER_SENDS:
            self._failing = False
            log.info(
                "%s output to %s is sending again",
                self.kind,
                self.destination,
                extra={"session_id": self.session_id},
            )

    @property
    def state(self) -> str:
        if not self.spec.enabled:
            return "off"
        if self._failing:
            return "failing"
        return "sending" if self.stats.frames_sent else "waiting"

    def describe(self) -> OutputStatus:
        return OutputStatus(
            **self.spec.model_dump(exclude_none=True),  # vmc: no points (left unset: absent)
            state=self.state,
            frames_sent=self.stats.frames_sent,
            frames_skipped_rate=self.stats.frames_skipped_rate,
            send_errors=self.stats.send_errors,
            last_error=self.stats.last_error,
        )

    def close(self) -> None:
        self._sock.close()
