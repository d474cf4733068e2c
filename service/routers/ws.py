"""WebSockets: `/v1/sessions/{id}/pose` (subscribe) and `/v1/sessions/{id}/ingest` (push).

Pose: query options `format` (json|binary), `rotation` (quat|rot6d|axis_angle|matrix),
`positions` (0|1), `max_rate` (Hz, within `wire.MAX_RATE_RANGE`), `binary_version` (1|2),
`from_seq` (resume), `token`; a bad option is refused (400) before the handshake. First message:
the JSON hello, then one message per frame (text JSON, or binary S2P2; S2P1 with
`binary_version=1`) and JSON `status` events. A frame that cannot be encoded is skipped, logged
and counted (`s2stream_frames_encode_errors`), never the end of the subscriber. Close codes:
1000 session closed, 1001 server going away, 1008 policy (auth), 1009 message too big, 1011 an
unexpected server error (logged).

Ingest: query options `transform` (identity|unity|zup: the app's tracking-space convention),
`token`. The app sends JSON or binary S2I1 messages with its own clock (`t_us`); errors are
answered with `{"type": "error", "reason": …}` and counted, the socket stays open. Each socket may
send `ingest_max_rate_hz` messages per second (a token bucket): the excess is dropped before it
is parsed, counted per socket and per session, and answered at most once a second. An app may
hold several sockets to one session (roaming); the source is connected while any is open.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse
from starlette.websockets import WebSocketDisconnected

from drivers.ingest import IngestSource
from drivers.transforms import PRESETS, SourceTransform
from service import ingest_wire, wire
from service.auth import AuthError, Scope
from service.deps import authorize_ws
from service.hub import Subscriber
from service.manager import SessionManager
from service.metrics import Metrics
from service.ratelimit import TokenBucket
from service.session import Session

log = logging.getLogger(__name__)
router = APIRouter(tags=["streams"])
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}
# The client went away (or the socket is already closed): the end of a stream, not an error.
_GONE = (WebSocketDisconnect, WebSocketDisconnected, OSError)
MAX_FROM_SEQ = 2**63 - 1
YIELD_EVERY = 16  # ingest messages between yields to the loop, so a backlog never starves others
RATE_NOTICE_S = 1.0  # at most one "over the rate" reply per socket this often


async def _deny(ws: WebSocket, status: int, reason: str) -> None:
    """Refuse the handshake with an HTTP status and a JSON reason (close 1008 if unsupported)."""
    try:
        await ws.send_denial_response(JSONResponse({"error": reason}, status_code=status))
    except RuntimeError:
        await ws.close(code=1008, reason=reason[:120])


async def _admit(ws: WebSocket, session_id: str, scope: Scope) -> Session | None:
    try:
        authorize_ws(ws, scope)
    except AuthError as exc:
        await _deny(ws, exc.status, exc.reason)
        return None
    manager: SessionManager = ws.app.state.manager
    session = manager.sessions.get(session_id)
    if session is None:
        await _deny(ws, 404, f"no session {session_id!r}")
        return None
    return session


def stream_options(query: dict[str, str]) -> tuple[wire.StreamOptions, int | None]:
    known = {"format", "rotation", "positions", "max_rate", "binary_version", "from_seq", "token"}
    unknown = sorted(set(query) - known)
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; accepted: {', '.join(sorted(known))}")
    positions = query.get("positions", "0").lower()
    if positions not in _TRUE | _FALSE:
        raise ValueError(f"positions={positions!r}; accepted: 0 or 1")
    try:
        max_rate = float(query["max_rate"]) if "max_rate" in query else None
        from_seq = int(query["from_seq"]) if "from_seq" in query else None
    except ValueError as exc:
        raise ValueError(f"bad number in the query: {exc}") from None
    if from_seq is not None and not 0 <= from_seq <= MAX_FROM_SEQ:
        raise ValueError(f"from_seq must be in [0, {MAX_FROM_SEQ}]")
    opts = wire.StreamOptions(
        format=query.get("format", "json"),
        rotation=query.get("rotation", "quat"),
        positions=positions in _TRUE,
        max_rate=max_rate,
        binary_version=_binary_version(query.get("binary_version")),
    )
    return opts, from_seq


def _binary_version(text: str | None) -> int:
    """The `binary_version` option: a version in `wire.BINARY_FORMATS`, by default the newest."""
    if text is None:
        return wire.BINARY_VERSION
    accepted = sorted(wire.BINARY_FORMATS)
    if text not in {str(v) for v in accepted}:
        raise ValueError(
            f"binary_version={text!r}; accepted: {' or '.join(str(v) for v in accepted)}"
        )
    return int(text)


@router.websocket("/v1/sessions/{session_id}/pose")
async def pose_stream(ws: WebSocket, session_id: str) -> None:
    session = await _admit(ws, session_id, Scope.SUBSCRIBE)
    if session is None:
        return
    try:
        opts, from_seq = stream_options(dict(ws.query_params))
    except ValueError as exc:
        await _deny(ws, 400, str(exc))
        return
    await ws.accept()
    streams: Streams = ws.app.state.streams
    sub, resume = session.hub.subscribe(from_seq)
    model = session.config.model
    body = session.announced_body
    hello = wire.hello(
        session_id=session.id,
        options=opts,
        rest_positions=session.rest_positions_at(body.value),
        body=body.to_json(),
        fps=model.fps,
        untrained=model.untrained,
        model=model.describe().model_dump(),
        resume=resume,
        session_state=session.state,
    )
    streams.add(sub)
    reader = asyncio.create_task(_drain_client(ws, sub))
    code, reason = 1000, "session closed"
    try:
        await ws.send_text(json.dumps(hello))
        await _send_frames(ws, sub, opts)
        if streams.shutting_down:
            code, reason = 1001, "server shutting down"
    except _GONE:
        code = 0
    except Exception:
        log.exception("pose socket of session %s failed", session.id)
        code, reason = 1011, "internal server error"
    finally:
        reader.cancel()
        session.hub.unsubscribe(sub)
        streams.remove(sub)
    if code:
        with contextlib.suppress(Exception):
            await ws.close(code=code, reason=reason)


async def _send_frames(ws: WebSocket, sub: Subscriber, opts: wire.StreamOptions) -> None:
    metrics: Metrics = ws.app.state.metrics
    min_gap_ns = int(1e9 / opts.max_rate) if opts.max_rate else 0
    last_sent = -(1 << 62)
    while True:
        item = await sub.next()
        if item is None:
            return
        if isinstance(item, dict):
            await ws.send_text(json.dumps(item))
            continue
        now = time.monotonic_ns()
        if min_gap_ns and now - last_sent < min_gap_ns:
            sub.stats.rate_skipped += 1
            continue
        last_sent = now
        t_publish = time.monotonic_ns()
        try:
            data = _encode(item, opts, t_publish)
        except (struct.error, ValueError, OverflowError, TypeError) as exc:
            # One bad frame must not cut the subscriber off: skip it, count it, say why.
            metrics.encode_errors.inc()
            log.warning("frame %d not sent: it cannot be encoded: %s", item.seq, exc)
            continue
        await (ws.send_bytes(data) if isinstance(data, bytes) else ws.send_text(data))
        sub.stats.sent += 1
        metrics.observe_sent(item, t_publish)


def _encode(frame: wire.PublishedFrame, opts: wire.StreamOptions, t_publish: int) -> bytes | str:
    if opts.format == "binary":
        return wire.encode_binary(frame, opts, t_publish)
    return wire.encode_json(frame, opts, t_publish)


async def _drain_client(ws: WebSocket, sub: Subscriber) -> None:
    """Notice the client leaving even while no frame is due (subscribers send nothing else)."""
    with contextlib.suppress(Exception):
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
    sub.close()


@router.websocket("/v1/sessions/{session_id}/ingest")
async def ingest_stream(ws: WebSocket, session_id: str) -> None:
    session = await _admit(ws, session_id, Scope.INGEST)
    if session is None:
        return
    source = session.source
    if not isinstance(source, IngestSource):
        await _deny(ws, 409, f"session {session.id} reads {session.config.source_url}, not ingest")
        return
    preset = ws.query_params.get("transform", "identity")
    if preset not in PRESETS:
        await _deny(ws, 400, f"transform={preset!r}; accepted: {', '.join(PRESETS)}")
        return
    transform = SourceTransform(preset)
    settings = ws.app.state.settings
    limit: int = settings.max_message_bytes
    conn = _IngestConn(TokenBucket(settings.ingest_max_rate_hz))
    await ws.accept()
    streams: Streams = ws.app.state.streams
    streams.ingest.add(ws)
    source.client_connected()
    try:
        await ws.send_text(json.dumps(_ingest_hello(session, preset, limit, conn.bucket.rate_hz)))
        await _ingest_loop(ws, streams, source, transform, conn, limit)
    except _GONE:
        pass
    except Exception:
        log.exception("ingest socket of session %s failed", session.id)
        with contextlib.suppress(Exception):
            await ws.close(code=1011, reason="internal server error")
    finally:
        streams.ingest.discard(ws)
        source.client_disconnected("ingest client went away")
        if conn.dropped:
            log.info("ingest socket of session %s: %d message(s) over the rate dropped",
                     session.id, conn.dropped)  # fmt: skip


@dataclass
class _IngestConn:
    """One ingest socket's rate limit and counters."""

    bucket: TokenBucket
    received: int = 0
    dropped: int = 0
    noticed_at: float = -math.inf

    def over_rate(self) -> dict[str, Any] | None:
        """Count one dropped message; the reply to send, at most once per `RATE_NOTICE_S`."""
        self.dropped += 1
        now = time.monotonic()
        if now - self.noticed_at < RATE_NOTICE_S:
            return None
        self.noticed_at = now
        rate = f"{self.bucket.rate_hz:g}"
        return {
            "type": "error",
            "reason": f"over ingest_max_rate_hz ({rate} messages/s): messages dropped",
            "dropped": self.dropped,
        }


async def _ingest_loop(
    ws: WebSocket,
    streams: Streams,
    source: IngestSource,
    transform: SourceTransform,
    conn: _IngestConn,
    limit: int,
) -> None:
    while not streams.shutting_down:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return
        conn.received += 1
        if conn.received % YIELD_EVERY == 0:
            await asyncio.sleep(0)  # queued messages come back without a yield otherwise
        data: bytes | str | None = msg.get("bytes") or msg.get("text")
        if data is None:
            continue
        if len(data) > limit:
            await ws.close(code=1009, reason=f"message over {limit} bytes")
            return
        if conn.bucket.take():
            reply = _ingest_one(source, transform, data)
        else:  # dropped unparsed: the flood costs as little as possible
            source.count_rate_dropped()
            reply = conn.over_rate()
        if reply is not None:
            await ws.send_text(json.dumps(reply))
    await ws.close(code=1001, reason="server shutting down")


def _ingest_hello(session: Session, preset: str, limit: int, max_rate_hz: float) -> dict[str, Any]:
    return {
        "type": "hello",
        "protocol": "s2stream.ingest",
        "version": ingest_wire.VERSION,
        "session": session.id,
        "roles": ["head", "left_hand", "right_hand"],
        "transform": preset,
        "max_message_bytes": limit,
        "max_rate_hz": max_rate_hz,
        "binary_magic": ingest_wire.MAGIC.decode(),
    }


def _ingest_one(
    source: IngestSource, transform: SourceTransform, data: bytes | str
) -> dict[str, Any] | None:
    try:
        msg = (
            ingest_wire.decode_binary(data)
            if isinstance(data, bytes)
            else ingest_wire.decode_json(data)
        )
    except ValueError as exc:
        source.message_fault(str(exc))
        return {"type": "error", "reason": str(exc)}
    rejected = 0
    for p in msg.poses:
        pos, ori = transform.apply(np.asarray(p.position), np.asarray(p.orientation))
        ok = source.push(
            p.role, pos.tolist(), ori.tolist(), t_device_us=msg.t_us, buttons=p.buttons
        )
        rejected += 0 if ok else 1
    if rejected:
        return {
            "type": "error",
            "reason": f"{rejected} pose(s) rejected: {source.status.last_error}",
        }
    return None


class Streams:
    """The live sockets, so shutdown can close them with 1001 before the server stops."""

    def __init__(self) -> None:
        self.subscribers: set[Subscriber] = set()
        self.ingest: set[WebSocket] = set()
        self.shutting_down = False

    def add(self, sub: Subscriber) -> None:
        self.subscribers.add(sub)

    def remove(self, sub: Subscriber) -> None:
        self.subscribers.discard(sub)

    async def drain(self, timeout_s: float = 3.0) -> None:
        self.shutting_down = True
        for sub in list(self.subscribers):
            sub.close()
        for ws in list(self.ingest):
            with contextlib.suppress(Exception):
                await ws.close(code=1001, reason="server shutting down")
        deadline = time.monotonic() + timeout_s
        while (self.subscribers or self.ingest) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
