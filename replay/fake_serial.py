"""A pty pair standing in for a serial tracker: the driver opens `pair.path` (the slave) with
pyserial like a real /dev/ttyUSB0; the test or replay player writes frames to the master.

    with PtyPair() as pair:
        source = SerialSource(pair.path, protocol="cobs")
        pair.write(encode_frame(pack_pose(p)))

Writes block once the kernel's pty buffer (~4 KiB) is full and nobody reads: write large amounts
from a thread (`write_in_background`) while the driver reads. `hangup()` closes the master, which
the driver sees as a disconnect (reads on the slave fail with EIO).

`VirtualSerialPort` adds hot-plug: a stable path (a symlink, like a udev /dev/serial/by-id name)
that `unplug()` removes (hanging up the pty) and `replug()` points at a fresh pty.
"""

from __future__ import annotations

import contextlib
import os
import pty
import tempfile
import threading
import tty
from collections.abc import Iterable
from pathlib import Path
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


class VirtualSerialPort:
    """A pty behind a stable symlink that can be unplugged and replugged."""

    def __init__(self, folder: Path | None = None) -> None:
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if folder is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="s2stream-tty-")
            folder = Path(self._tmp.name)
        self.path = str(folder / "tracker0")
        self.pty: PtyPair | None = None
        self.replug()

    @property
    def plugged(self) -> bool:
        return self.pty is not None

    def write(self, data: bytes) -> None:
        if self.pty is None:
            raise OSError(f"{self.path} is unplugged")
        self.pty.write(data)

    def write_in_background(self, data: bytes) -> threading.Thread:
        if self.pty is None:
            raise OSError(f"{self.path} is unplugged")
        return self.pty.write_in_background(data)

    def unplug(self) -> None:
        if self.pty is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            self.pty.close()
            self.pty = None

    def replug(self) -> None:
        self.unplug()
        self.pty = PtyPair()
        tmp_link = self.path + ".new"
        os.symlink(self.pty.path, tmp_link)
        os.replace(tmp_link, self.path)  # atomic: the driver never sees a half-made link

    def close(self) -> None:
        self.unplug()
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self) -> VirtualSerialPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
