"""A pty pair standing in for a serial tracker: the driver opens `pair.path` (the slave) with
pyserial like a real /dev/ttyUSB0; the test or replay player writes frames to the master.

    with PtyPair() as pair:
        source = SerialSource(pair.path, protocol="cobs")
        pair.write(encode_frame(pack_pose(p)))

Writes block once the kernel's pty buffer (~4 KiB) is full and nobody reads: write large amounts
from a thread (`write_in_background`) while the driver reads. `hangup()` closes the master, which
the driver sees as a disconnect (reads on the slave fail with EIO).
"""

from __future__ import annotations

import contextlib
import os
import pty
import threading
import tty
from collections.abc import Iterable
from types import TracebackType

from drivers.protocol import PosePayload, encode_frame, encode_text, pack_pose


def encode_stream(payloads: Iterable[PosePayload], protocol: str) -> bytes:
    """The bytes a tracker speaking `protocol` ("cobs" or "text") sends for these payloads."""
    if protocol == "cobs":
        return b"".join(encode_frame(pack_pose(p)) for p in payloads)
    if protocol == "text":
        return b"".join(encode_text(p) for p in payloads)
    raise ValueError(f"unknown serial protocol {protocol!r}; accepted: cobs, text")


class PtyPair:
    def __init__(self) -> None:
        self.master_fd, self._slave_fd = pty.openpty()
        tty.setraw(self._slave_fd)  # no echo, no line editing: bytes pass through unchanged
        self.path = os.ttyname(self._slave_fd)
        self._lock = threading.Lock()
        self.closed = False

    def write(self, data: bytes) -> None:
        with self._lock:
            view = memoryview(data)
            while view:
                n = os.write(self.master_fd, view)
                view = view[n:]

    def write_payloads(self, payloads: Iterable[PosePayload], protocol: str = "cobs") -> None:
        self.write(encode_stream(payloads, protocol))

    def write_in_background(self, data: bytes) -> threading.Thread:
        thread = threading.Thread(target=self._write_quietly, args=(data,), daemon=True)
        thread.start()
        return thread

    def _write_quietly(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # the pair was closed while writing: the test is over
            self.write(data)

    def hangup(self) -> None:
        """Close the master side: the driver's next read fails like an unplugged adapter."""
        if not self.closed:
            self.closed = True
            os.close(self.master_fd)

    def close(self) -> None:
        self.hangup()
        if self._slave_fd >= 0:
            os.close(self._slave_fd)
            self._slave_fd = -1

    def __enter__(self) -> PtyPair:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
