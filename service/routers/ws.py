"""WebSockets: `/v1/sessions/{id}/pose` (subscribe) and `/v1/sessions/{id}/ingest` (push).

Pose: query options `format` (json|binary), `rotation` (quat|rot6d|axis_angle|matrix),
`positions` (0|1), `max_rate` (Hz), `from_seq` (resume), `token`. First message: the JSON hello,
then one message per frame (text JSON or binary S2P1) and JSON `status` events. Close codes: 1000
session closed, 1001 server going away, 1008 policy (auth), 1009 message too big.

Ingest: query options `transform` (identity|unity|zup: the app's tracking-space convention),
`token`. The app sends JSON or binary S2I1 messages with its own clock (`t_us`); errors are
answered with `{"type": "error", "reason": …}` and counted, the socket stays open.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from drivers.ingest import IngestSource
from drivers.transforms import PRESETS, SourceTransform
from service import ingest_wire, wire
from service.auth import AuthError, Scope
from service.deps import authorize_ws
from service.hub import Subscriber
from service.manager import SessionManager
from service.session import Session

router = APIRouter(tags=["streams"])
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}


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
    known = {"format", "rotation", "positions", "max_rate", "from_seq", "token"}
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
    if from_seq is not None and from_seq < 0:
        raise ValueError("from_seq must be ≥ 0")
    opts = wire.StreamOptions(
        format=query.get("format", "json"),
        rotation=query.get("rotation", "quat"),
        positions=positions in _TRUE,
        max_rate=max_rate,
    )
    return opts, from_seq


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
    hello = wire.hello(
        session_id=session.id,
        options=opts,
        rest_positions=model.rest_positions(),
        fps=model.fps,
        untrained=model.untrained,
        model=model.describe(),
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
    except (WebSocketDisconnect, RuntimeError, OSError):
        code = 0
    finally:
        reader.cancel()
        session.hub.unsubscribe(sub)
        streams.remove(sub)
    if code:
        with contextlib.suppress(Exception):
            await ws.close(code=code, reason=reason)


async def _send_frames(ws: WebSocket, sub: Subscriber, opts: wire.StreamOptions) -> None:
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
        if opts.format == "binary":
            await ws.send_bytes(wire.encode_binary(item, opts, t_publish))
        else:
            await ws.send_text(wire.encode_json(item, opts, t_publish))
        sub.stats.sent += 1
        ws.app.state.metrics.observe_sent(item, t_publish)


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
    limit: int = ws.app.state.settings.max_message_bytes
    await ws.accept()
    streams: Streams = ws.app.state.streams
    streams.ingest.add(ws)
    source.client_connected()
    await ws.send_text(json.dumps(_ingest_hello(session, preset, limit)))
    try:
        while not streams.shutting_down:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            data: bytes | str | None = msg.get("bytes") or msg.get("text")
            if data is None:
                continue
            if len(data) > limit:
                await ws.close(code=1009, reason=f"message over {limit} bytes")
                break
            reply = _ingest_one(source, transform, data)
            if reply is not None:
                await ws.send_text(json.dumps(reply))
        else:
            await ws.close(code=1001, reason="server shutting down")
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass
    finally:
        streams.ingest.discard(ws)
        source.client_disconnected("ingest client went away")


def _ingest_hello(session: Session, preset: str, limit: int) -> dict[str, Any]:
    return {
        "type": "hello",
        "protocol": "s2stream.ingest",
        "version": ingest_wire.VERSION,
        "session": session.id,
        "roles": ["head", "left_hand", "right_hand"],
        "transform": preset,
        "max_message_bytes": limit,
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
