"""Serial source over a real pty: both protocols, garbage resync, hang-up, bad ports/options."""

from __future__ import annotations

import asyncio

import pytest

from drivers.base import ErrorKind
from drivers.protocol import encode_frame, encode_text, nmea_checksum, pack_pose
from drivers.registry import open_source
from drivers.serialport import SerialSource, enumerate_serial
from replay.fake_serial import PtyPair, encode_stream
from tests.drivers.harness import FAST_RETRY, eventually, pose, take


@pytest.mark.parametrize("protocol", ["cobs", "text"])
def test_resyncs_after_garbage_and_delivers_every_later_frame(protocol: str) -> None:
    async def main() -> None:
        with PtyPair() as pty:
            src = open_source(f"serial://{pty.path}?protocol={protocol}&baud=115200")
            await src.open()
            payloads = [pose(i, 1000 * (i + 1)) for i in range(10)]
            garbage = b"\xde\xad\xbe\xef\x01\x02 noise $POS"
            data = (
                encode_stream(payloads[:5], protocol)
                + garbage
                + encode_stream(payloads[5:], protocol)
            )
            writer = pty.write_in_background(data)
            got = await take(src, 10)
            writer.join()
            assert [s.seq for s in got] == list(range(10))
            assert src.status.errors[ErrorKind.FRAMING] >= 1
            assert src.status.errors[ErrorKind.CRC] == 0
            await src.close()

    asyncio.run(main())


def test_frames_split_across_many_small_writes() -> None:
    async def main() -> None:
        with PtyPair() as pty:
            src = SerialSource(pty.path, protocol="cobs")
            await src.open()
            data = b"".join(encode_frame(pack_pose(pose(i, 100 * (i + 1)))) for i in range(4))
            reader = asyncio.ensure_future(take(src, 4))
            for i in range(0, len(data), 3):
                await asyncio.to_thread(pty.write, data[i : i + 3])
            assert [s.seq for s in await reader] == [0, 1, 2, 3]
            assert sum(src.status.errors.values()) == 0
            await src.close()

    asyncio.run(main())


def test_text_checksum_error_is_crc_and_bad_field_count_is_length() -> None:
    async def main() -> None:
        with PtyPair() as pty:
            src = open_source(f"serial://{pty.path}?protocol=text")
            await src.open()
            line = encode_text(pose(1, 100))
            star = line.index(b"*")
            flipped = int(line[star + 1 : star + 3], 16) ^ 0xFF
            wrong_sum = line[: star + 1] + b"%02X\r\n" % flipped
            inner = b"POSE,0,2,200,0,0,0"
            short = b"$" + inner + b"*%02X\r\n" % nmea_checksum(inner)
            pty.write(wrong_sum + short + encode_text(pose(3, 300)))
            (sample,) = await take(src, 1)
            assert sample.seq == 3
            assert src.status.errors[ErrorKind.CRC] == 1
            assert src.status.errors[ErrorKind.LENGTH] == 1
            await src.close()

    asyncio.run(main())


def test_hangup_is_a_disconnect() -> None:
    async def main() -> None:
        pty = PtyPair()
        src = open_source(f"serial://{pty.path}?{FAST_RETRY}")
        await src.open()
        pty.write(encode_frame(pack_pose(pose(1, 10))))
        await take(src, 1)
        reader = asyncio.ensure_future(take(src, 1, timeout_s=30))
        pty.close()
        await eventually(lambda: not src.status.connected)
        assert src.status.errors[ErrorKind.DISCONNECT] == 1
        await src.close()
        with pytest.raises(StopAsyncIteration):
            await reader

    asyncio.run(main())


def test_missing_port_fails_clearly() -> None:
    async def main() -> None:
        src = open_source("serial:///dev/does-not-exist-s2stream")
        with pytest.raises(OSError, match="cannot open serial port '/dev/does-not-exist-s2stream'"):
            await src.open()

    asyncio.run(main())


def test_bad_options_are_rejected() -> None:
    with pytest.raises(ValueError, match="accepted: cobs, text"):
        open_source("serial:///dev/ttyUSB0?protocol=slip")
    with pytest.raises(ValueError, match="not an integer"):
        open_source("serial:///dev/ttyUSB0?baud=fast")
    with pytest.raises(ValueError, match="give a port"):
        open_source("serial://?baud=9600")


def test_baud_comes_from_url_or_default() -> None:
    a = open_source("serial:///dev/ttyX?baud=115200")
    b = open_source("serial:///dev/ttyX")
    assert isinstance(a, SerialSource) and isinstance(b, SerialSource)
    assert (a.baud, b.baud) == (115200, 921600)
    assert a.port == "/dev/ttyX"


def test_enumerate_serial_returns_a_list() -> None:
    # This machine may have no serial ports; the call itself must work (pyserial list_ports).
    ports = enumerate_serial()
    assert all(p.device for p in ports)
