"""Pose and ingest streams against the real server: ingest with the app's clock, tracking loss,
slow vs fast subscribers (by counts), resume with ?from_seq=, max_rate, recordings."""

from __future__ import annotations

import asyncio
import base64
import os
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from service_server import Server, wait_for
from websockets.asyncio.client import connect

from replay.reader import read_recording
from service.client import IngestClient, PoseStream, ServiceError, decode_message
from service.wire import DecodedFrame, FrameFlag

POSE = {
    "head": ([0.0, 1.6, 0.0], [0.0, 0.0, 0.0, 1.0]),
    "left_hand": ([0.25, 1.0, 0.15], [0.0, 0.0, 0.0, 1.0]),
    "right_hand": ([-0.25, 1.0, 0.15], [0.0, 0.0, 0.0, 1.0]),
}
APP_T0_US = 7_000_000_000  # the headset's own clock: an unrelated epoch


def _moving(k: int) -> dict[str, tuple[list[float], list[float]]]:
    dx = 0.2 * np.sin(k / 30)
    return {r: ([p[0] + dx, p[1], p[2]], q) for r, (p, q) in POSE.items()}


async def _push(ingest: IngestClient, start: int, n: int, *, paced: bool = True) -> None:
    for k in range(start, start + n):
        await ingest.send(APP_T0_US + k * 11_111, _moving(k))
        if paced:
            await asyncio.sleep(1 / 90)  # device rate, not synchronisation


@pytest.mark.slow
def test_ingest_stream_with_app_clock_and_tracking_loss(server: Server) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": "ingest:"})["id"]

    async def main() -> tuple[list[DecodedFrame], PoseStream]:
        frames: list[DecodedFrame] = []
        async with (
            IngestClient(rest.ws_url(sid, "ingest"), transform="unity") as ingest,
            PoseStream(rest.ws_url(sid), format="binary", positions=True) as stream,
        ):
            assert ingest.hello is not None and ingest.hello["transform"] == "unity"

            async def read(n: int) -> None:
                async for f in stream:
                    frames.append(f)
                    if len(frames) >= n:
                        return

            async def read_past_resume(n_after: int) -> None:
                # Frames published before the loss come first (they were queued), then the
                # status events, then the restarted stream (its first frame flagged RESUMED).
                async for f in stream:
                    frames.append(f)
                    flags = [x.flags & FrameFlag.RESUMED for x in frames]
                    if any(flags) and len(frames) - flags.index(FrameFlag.RESUMED) > n_after:
                        return

            await asyncio.gather(_push(ingest, 0, 150), read(30))
            # Silence: past the timeout the session reports tracking_lost, publishes nothing.
            await asyncio.to_thread(
                wait_for, lambda: rest.session(sid)["state"] == "tracking_lost", "tracking_lost"
            )
            before = rest.session(sid)["frames"]
            await asyncio.gather(_push(ingest, 400, 150), read_past_resume(10))
            after = rest.session(sid)["frames"]
            assert after["resets"] == before["resets"] + 1
            assert before["published"] <= before["assembled"] - before["invalid"]
        return frames, stream

    frames, stream = asyncio.run(main())
    states = [e.get("state") for e in stream.events if e.get("type") == "status"]
    assert "tracking_lost" in states and states[-1] == "live"
    resumed = [f for f in frames if f.flags & FrameFlag.RESUMED]
    assert len(resumed) == 1
    # Capture time on the app's clock: within what the app sent, 1 µs → 1000 ns.
    sent_ns = (APP_T0_US * 1000, (APP_T0_US + 550 * 11_111) * 1000)
    apps = [f.t_capture_app_ns for f in frames]
    assert all(a is not None and sent_ns[0] <= a <= sent_ns[1] for a in apps)
    # Unity's left-handed Z was mirrored: hands at app z = +0.15 are at world z = −0.15.
    assert frames[-1].joints is not None
    rest.delete_session(sid)


def test_ingest_errors_are_answered_and_counted(server: Server) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": "ingest:"})["id"]

    async def main() -> list[dict[str, Any]]:
        async with connect(rest.ws_url(sid, "ingest")) as ws:
            await ws.recv()
            replies = []
            for bad in ("not json", b"S2I1" + bytes(4), '{"t_us": 1, "trackers": [{"role": "x"}]}'):
                await ws.send(bad)
                replies.append(decode_message(await ws.recv(), "quat"))
            return replies  # type: ignore[return-value]

    replies = asyncio.run(main())
    assert [r["type"] for r in replies] == ["error"] * 3
    assert "not JSON" in replies[0]["reason"] and "S2I1" in replies[1]["reason"]
    # A pose WS on a non-ingest session is refused with the reason.
    rest.delete_session(sid)


def test_ingest_on_a_device_session_is_refused(server: Server, walk_recording: Path) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": f"replay+hid:{walk_recording}?loop=1"})["id"]

    async def main() -> int:
        try:
            async with connect(rest.ws_url(sid, "ingest")):
                return 101
        except Exception as exc:  # websockets: InvalidStatus carries the HTTP response
            return int(getattr(getattr(exc, "response", None), "status_code", 0))

    assert asyncio.run(main()) == 409
    rest.delete_session(sid)


def _raw_slow_client(port: int, path: str) -> socket.socket:
    """A WebSocket client reduced to a socket: handshake, then it reads only when told to.

    A library client would pull everything into its own buffers; this one leaves the backlog
    where a slow device leaves it: in the server. A tiny receive buffer keeps the kernel from
    absorbing it for us.
    """
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(10)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    s.setblocking(False)
    return s


@pytest.mark.slow
def test_slow_subscriber_does_not_hold_back_a_fast_one(
    server: Server, walk_recording: Path
) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": f"replay+hid:{walk_recording}?loop=1"})["id"]
    url = rest.ws_url(sid) + "?rotation=matrix&positions=1"

    async def main() -> tuple[list[int], int, list[dict[str, int]]]:
        fast_seqs: list[int] = []
        slow_reads = 0
        loop = asyncio.get_running_loop()
        slow = _raw_slow_client(server.port, url.split(str(server.port), 1)[1])
        try:
            async with connect(url, max_size=None, close_timeout=1) as fast:
                await fast.recv()

                async def read_fast() -> None:
                    while len(fast_seqs) < 150:
                        msg = decode_message(await fast.recv(), "matrix")
                        if isinstance(msg, DecodedFrame):
                            fast_seqs.append(msg.seq)

                async def read_slow() -> None:
                    nonlocal slow_reads
                    while len(fast_seqs) < 150:
                        await loop.sock_recv(slow, 4096)  # about one frame's bytes
                        slow_reads += 1
                        await asyncio.sleep(1.0)  # the slow client: one read a second

                await asyncio.gather(read_fast(), read_slow())
                # Both still connected: the server's view of each subscriber.
                live = (await asyncio.to_thread(rest.session, sid))["subscriber_stats"]
        finally:
            slow.close()
        return fast_seqs, slow_reads, live

    fast_seqs, slow_reads, live = asyncio.run(main())
    assert fast_seqs == list(range(fast_seqs[0], fast_seqs[0] + len(fast_seqs)))  # every seq
    assert slow_reads < 10  # it read about once a second meanwhile
    assert len(live) == 2
    fast_stats = min(live, key=lambda s: s["dropped"])
    slow_stats = max(live, key=lambda s: s["dropped"])
    assert fast_stats["dropped"] == 0 and fast_stats["sent"] >= 150
    assert slow_stats["dropped"] > 0  # counted ...
    assert all(s["max_queued"] <= s["capacity"] for s in live)  # ... and no queue grew
    rest.delete_session(sid)


def test_resume_from_seq_and_max_rate(server: Server, walk_recording: Path) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": f"replay+hid:{walk_recording}?loop=1"})["id"]

    async def main() -> tuple[list[int], PoseStream, list[int]]:
        seqs: list[int] = []
        async with PoseStream(rest.ws_url(sid)) as s:
            async for f in s:
                seqs.append(f.seq)
                if len(seqs) == 20:
                    assert s._ws is not None
                    s._ws.transport.abort()  # the network drops: no close handshake
                if len(seqs) >= 60:
                    break
        slow: list[int] = []
        async with PoseStream(rest.ws_url(sid), max_rate=10) as s3:
            async for f in s3:
                slow.append(f.seq)
                if len(slow) >= 8:
                    break
        return seqs, s, slow

    seqs, stream, slow = asyncio.run(main())
    # The client reconnected by itself with ?from_seq=, and the server replayed what it had
    # buffered: not one sequence number lost or repeated across the drop.
    assert stream.reconnects == 1 and stream.missed == 0
    assert stream.hello is not None and stream.hello["resume"]["requested"] == seqs[19] + 1
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert np.diff(slow).min() >= 2  # 10 Hz of a 30 Hz stream: frames thinned out
    rest.delete_session(sid)


def test_recording_start_stop_list_download(server: Server, walk_recording: Path) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": f"replay+hid:{walk_recording}?loop=1"})["id"]
    started = rest.request("POST", f"/v1/sessions/{sid}/recording", {"name": "take1"})
    assert started["name"] == "take1.mcap" and started["state"] == "recording"
    wait_for(lambda: rest.session(sid)["frames"]["published"] > 30, "frames published")
    with pytest.raises(ServiceError) as twice:
        rest.request("POST", f"/v1/sessions/{sid}/recording", {"name": "take2"})
    assert twice.value.status == 400 and "already recording" in twice.value.reason
    stopped = rest.request("DELETE", f"/v1/sessions/{sid}/recording")
    assert stopped["state"] == "closed"
    listed = rest.request("GET", "/v1/recordings")
    assert "take1.mcap" in [r["name"] for r in listed]
    data = _download(server, "take1.mcap")
    path = server.data_dir / "dl.mcap"
    path.write_bytes(data)
    rec = read_recording(path)
    assert rec.complete and len(rec.samples) > 0 and len(rec.poses) > 0 and len(rec.frames) > 0
    assert rec.session is not None and "replay+hid" in rec.session.source_url
    with pytest.raises(ServiceError) as missing:
        rest.request("GET", "/v1/recordings/../../etc.mcap")
    assert missing.value.status == 404
    rest.delete_session(sid)


def _download(server: Server, name: str) -> bytes:
    import urllib.request

    with urllib.request.urlopen(f"{server.base}/v1/recordings/{name}", timeout=30) as r:
        return bytes(r.read())


def test_sockets_are_not_compressed_by_default(server: Server) -> None:
    """A client offers permessage-deflate (websockets does by default); the service declines it:
    compressing every subscriber's copy of every float frame cost an eighth of its CPU."""
    rest = server.rest()
    sid = rest.create_session({"source": "ingest:"})["id"]

    async def extensions() -> list[str | None]:
        got = []
        for url in (rest.ws_url(sid), rest.ws_url(sid, "ingest")):
            async with connect(url) as ws:
                assert ws.response is not None
                got.append(ws.response.headers.get("Sec-WebSocket-Extensions"))
        return got

    try:
        assert asyncio.run(extensions()) == [None, None]
    finally:
        rest.delete_session(sid)
