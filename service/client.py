"""Client library: REST helpers, pose stream clients (async and sync) and an ingest client.

    rest = RestClient("http://127.0.0.1:8000", token=ADMIN)
    sid = rest.create_session({"source": "ingest:"})["id"]
    async with PoseStream(rest.ws_url(sid), rotation="quat", positions=True) as stream:
        async for frame in stream:            # DecodedFrame: numpy arrays
            print(frame.seq, frame.stride, frame.root_translation)

Streams reconnect after a dropped connection (not after a clean close 1000/1001 unless asked) and
resume with `?from_seq=` the frame after the last one received; the server replays what it still
buffers, and `stream.missed` counts the frames it no longer had. A refused REST call or handshake
(bad token, unknown session, …) raises `ServiceError` with the server's status and message.

Binary frames of either version decode (`frame.stride` is 1 from version 1). `binary_version=`
asks the server for one; left out, the server's default is taken and the option is not sent, so
a server that predates the option still accepts the connection.

Needs only numpy and websockets (`pip install s2stream`): no torch, no server dependencies.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import urllib.error
import urllib.request
from collections.abc import AsyncIterator, Iterator
from typing import Any
from urllib.parse import urlencode, urlsplit, urlunsplit

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, ConnectionClosedOK, InvalidStatus
from websockets.sync.client import connect as sync_connect

from service import ingest_wire, wire
from service.ingest_wire import IngestMessage, IngestPose

DecodedFrame = wire.DecodedFrame


class ServiceError(Exception):
    """The server refused a REST call or a WebSocket handshake: its HTTP status and message.

    401 no token, 403 wrong token, 404 no such session, 409 conflict (e.g. ingest into a device
    session), 400/422 bad request; `reason` is the server's own message.
    """

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(f"HTTP {status}: {reason}")
        self.status, self.reason = status, reason

    @classmethod
    def from_body(cls, status: int, body: bytes) -> ServiceError:
        """From an error answer's body: the server sends `{"error": "…"}`; anything else as text."""
        text = body.decode(errors="replace").strip()
        try:
            reason = json.loads(text).get("error", text)
        except (json.JSONDecodeError, AttributeError):
            reason = text
        return cls(status, str(reason) or f"HTTP status {status}")


@contextlib.contextmanager
def _refusals() -> Iterator[None]:
    """Turn a refused WebSocket handshake into a `ServiceError` (server status and message)."""
    try:
        yield
    except InvalidStatus as exc:
        raise ServiceError.from_body(
            exc.response.status_code, bytes(exc.response.body or b"")
        ) from None


class RestClient:
    """Tiny blocking REST client (stdlib only)."""

    def __init__(self, base_url: str, *, token: str | None = None, timeout_s: float = 30.0) -> None:
        self.base = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout_s

    def request(self, method: str, path: str, body: Any = None, *, raw: bytes | None = None) -> Any:
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        req = urllib.request.Request(self.base + path, data=data, method=method)
        if body is not None:
            req.add_header("Content-Type", "application/json")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                payload = resp.read()
        except urllib.error.HTTPError as exc:
            raise ServiceError.from_body(exc.code, exc.read()) from None
        return json.loads(payload) if payload else None

    def create_session(self, body: dict[str, Any]) -> dict[str, Any]:
        result: dict[str, Any] = self.request("POST", "/v1/sessions", body)
        return result

    def session(self, session_id: str) -> dict[str, Any]:
        result: dict[str, Any] = self.request("GET", f"/v1/sessions/{session_id}")
        return result

    def delete_session(self, session_id: str) -> None:
        self.request("DELETE", f"/v1/sessions/{session_id}")

    def ws_url(self, session_id: str, kind: str = "pose") -> str:
        parts = urlsplit(self.base)
        scheme = "wss" if parts.scheme == "https" else "ws"
        return urlunsplit((scheme, parts.netloc, f"/v1/sessions/{session_id}/{kind}", "", ""))


def _stream_url(url: str, params: dict[str, Any]) -> str:
    parts = urlsplit(url)
    query = {k: v for k, v in params.items() if v is not None}
    sep = "&" if parts.query else ""
    return urlunsplit(parts._replace(query=parts.query + sep + urlencode(query)))


def decode_message(
    data: str | bytes, rotation: str, binary_version: int | None = None
) -> DecodedFrame | dict[str, Any]:
    """A frame (binary or JSON `frame`) as arrays, other JSON messages as dicts.

    `binary_version`: the binary version asked for; a binary frame of another is a ValueError.
    """
    if isinstance(data, bytes):
        return wire.decode_binary(data, binary_version)
    msg = json.loads(data)
    if isinstance(msg, dict) and msg.get("type") == "frame":
        return wire.decode_json(msg, rotation)
    if not isinstance(msg, dict):
        raise ValueError("pose stream message is not a JSON object")
    return msg


def _validate(
    format: str, rotation: str, positions: bool, max_rate: float | None, binary_version: int | None
) -> None:
    """Refuse bad stream options before connecting (ValueError naming the option)."""
    version = wire.BINARY_VERSION if binary_version is None else binary_version
    wire.StreamOptions(format, rotation, positions, max_rate, version)


class PoseStream:
    """Async pose stream with reconnect + resume. Iterate for `DecodedFrame`s."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        format: str = "json",
        rotation: str = "quat",
        positions: bool = False,
        max_rate: float | None = None,
        binary_version: int | None = None,
        reconnect: bool = True,
        max_retries: int = 20,
        open_timeout_s: float = 10.0,
    ) -> None:
        _validate(format, rotation, positions, max_rate, binary_version)
        self.url, self.token = url, token
        self.params: dict[str, Any] = {
            "format": format,
            "rotation": rotation,
            "positions": int(positions),
            "max_rate": max_rate,
            "binary_version": binary_version,
        }
        self.rotation, self.binary_version = rotation, binary_version
        self.reconnect, self.max_retries = reconnect, max_retries
        self.open_timeout = open_timeout_s
        self.hello: dict[str, Any] | None = None
        self.events: list[dict[str, Any]] = []
        self.last_seq: int | None = None
        self.missed = 0
        self.reconnects = 0
        self.close_code: int | None = None
        self._ws: ClientConnection | None = None

    async def __aenter__(self) -> PoseStream:
        await self._connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()
            self._ws = None

    async def _connect(self) -> None:
        params = dict(self.params)
        if self.last_seq is not None:
            params["from_seq"] = self.last_seq + 1
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        with _refusals():
            self._ws = await connect(
                _stream_url(self.url, params),
                additional_headers=headers,
                open_timeout=self.open_timeout,
                max_size=None,
            )
        hello = json.loads(await self._ws.recv())
        if hello.get("type") != "hello":
            raise ValueError(f"expected a hello, got {hello.get('type')!r}")
        self.hello = hello
        self.missed += int(hello.get("resume", {}).get("missed") or 0)

    def __aiter__(self) -> AsyncIterator[DecodedFrame]:
        return self._frames()

    async def _frames(self) -> AsyncIterator[DecodedFrame]:
        retries = 0
        while True:
            ws = self._ws
            if ws is None:
                return
            try:
                data = await ws.recv()
            except ConnectionClosedOK as exc:
                self.close_code = exc.rcvd.code if exc.rcvd else None
                return
            except ConnectionClosed as exc:
                self.close_code = exc.rcvd.code if exc.rcvd else None
                if not self.reconnect or retries >= self.max_retries:
                    raise
                retries += 1
                await asyncio.sleep(min(0.1 * 2**retries, 2.0))
                with contextlib.suppress(OSError, ConnectionClosed, TimeoutError):
                    await self._connect()
                    self.reconnects += 1
                continue
            item = decode_message(data, self.rotation, self.binary_version)
            if isinstance(item, dict):
                self.events.append(item)
                continue
            retries = 0
            self.last_seq = item.seq
            yield item


class SyncPoseStream:
    """Blocking pose stream (no reconnect): `for frame in SyncPoseStream(url): …`."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        format: str = "json",
        rotation: str = "quat",
        positions: bool = False,
        max_rate: float | None = None,
        binary_version: int | None = None,
        from_seq: int | None = None,
        timeout_s: float = 10.0,
    ) -> None:
        _validate(format, rotation, positions, max_rate, binary_version)
        params = {
            "format": format,
            "rotation": rotation,
            "positions": int(positions),
            "max_rate": max_rate,
            "binary_version": binary_version,
            "from_seq": from_seq,
        }
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self.rotation, self.binary_version = rotation, binary_version
        self.timeout = timeout_s
        with _refusals():
            self._ws = sync_connect(
                _stream_url(url, params),
                additional_headers=headers,
                open_timeout=timeout_s,
                max_size=None,
            )
        self.hello: dict[str, Any] = json.loads(self._ws.recv(timeout=timeout_s))
        self.events: list[dict[str, Any]] = []
        self.close_code: int | None = None

    def __iter__(self) -> Iterator[DecodedFrame]:
        while True:
            try:
                data = self._ws.recv(timeout=self.timeout)
            except ConnectionClosed as exc:
                self.close_code = exc.rcvd.code if exc.rcvd else None
                return
            item = decode_message(data, self.rotation, self.binary_version)
            if isinstance(item, dict):
                self.events.append(item)
                continue
            yield item

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> SyncPoseStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class IngestClient:
    """Push a headset app's poses: `await ingest.send(t_us, {"head": (pos, quat), …})`."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        transform: str = "identity",
        binary: bool = True,
    ) -> None:
        self.url = _stream_url(url, {"transform": transform})
        self.token, self.binary = token, binary
        self.hello: dict[str, Any] | None = None
        self._ws: ClientConnection | None = None

    async def __aenter__(self) -> IngestClient:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        with _refusals():
            self._ws = await connect(self.url, additional_headers=headers)
        self.hello = json.loads(await self._ws.recv())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._ws is not None:
            await self._ws.close()

    async def send(
        self, t_us: int, poses: dict[str, tuple[Any, Any]], buttons: dict[str, int] | None = None
    ) -> None:
        from drivers.base import Role

        assert self._ws is not None, "use `async with IngestClient(...)`"
        msg = IngestMessage(
            t_us,
            [
                IngestPose(
                    Role.from_name(role),
                    tuple(float(v) for v in pos),  # type: ignore[arg-type]
                    tuple(float(v) for v in quat),  # type: ignore[arg-type]
                    (buttons or {}).get(role, 0),
                )
                for role, (pos, quat) in poses.items()
            ],
        )
        await self._ws.send(
            ingest_wire.encode_binary(msg) if self.binary else ingest_wire.encode_json(msg)
        )
