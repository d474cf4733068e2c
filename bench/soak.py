"""Soak test of the real service with injected faults; writes (and prints) one JSON object.

    .venv/bin/python bench/soak.py [--sessions 8] [--subscribers 4] [--duration 600]
                                   [--fault-every 30] [--port P] [--out PATH] [--checkpoint PT]
                                   [--seed S]

Starts `s2stream serve` with tokens for every role, creates ingest sessions over REST, feeds each
from its own ingest WebSocket (the demo walk's tracker samples from assets/demo.mcap at 90 Hz,
each session from its own start offset) and reads every session with several pose subscribers.
On a schedule, one session at a time gets a fault, cycling through the kinds in `FAULTS`. Every
await is bounded and the report is written even when a session or the server fails. Not run in
CI (docs/ops.md, "Soak and fuzz").
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import secrets
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import WebSocketException

from drivers.base import TRACKED_ROLES, Role, TrackerSample
from drivers.validate import ValidatorConfig
from replay.reader import iter_inputs

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "assets" / "demo.mcap"
RATE_HZ = 90.0
STUCK_S = 5.0  # a session with no new frame for this long while its app sends is stuck
SLOW_S = 10.0  # how long a slow subscriber stops reading
FLOOD_MESSAGES = 2000
CLOCK_RESTART_US = 1_000  # the app's clock after a restart
IO_TIMEOUT_S = 10.0  # every socket or HTTP step
START_TIMEOUT_S = 180.0  # model load and warm-up
RSS_EVERY_S = 30.0
FAULTS = ("clock_restart", "roaming", "flood", "malformed", "slow_subscriber")
SEQ = struct.Struct("<Q")  # S2P1/S2P2 frame: seq at offset 8
TRACKERS = 3  # poses per ingest message; the source counts drops per pose
NOT_DROPS = ("disconnect", "io")  # source error kinds that are not lost samples
# Subscriber sockets buffer little, so a reader that stops pushes back on the server quickly
# (loopback buffers would otherwise absorb minutes of frames), as a phone on a bad link does.
SUBSCRIBER_RCVBUF = 16 * 1024
SUBSCRIBER_MAX_QUEUE = 4

T = TypeVar("T")


async def bounded(aw: Awaitable[T], timeout: float = IO_TIMEOUT_S) -> T:
    return await asyncio.wait_for(aw, timeout)


# --- the walk the apps replay ---------------------------------------------------------------


def demo_frames(path: Path = DEMO) -> list[list[dict[str, Any]]]:
    """The demo's samples as 3-tracker ingest poses: one entry each time every role has moved."""
    latest: dict[Role, dict[str, Any]] = {}
    frames: list[list[dict[str, Any]]] = []
    for item in iter_inputs(path):
        if not isinstance(item, TrackerSample) or item.role not in TRACKED_ROLES:
            continue
        latest[item.role] = {
            "role": item.role.wire_name,
            "position": [float(v) for v in item.position],
            "orientation": [float(v) for v in item.orientation],
        }
        if len(latest) == len(TRACKED_ROLES) and item.role is TRACKED_ROLES[-1]:
            frames.append([latest[r] for r in TRACKED_ROLES])
    if not frames:
        raise ValueError(f"{path}: no complete tracker frames")
    return frames


def malformed_messages(limit: int) -> list[str]:
    """Bad messages an app might send; the last one is over the size limit (the server closes)."""
    good = {"role": "head", "position": [0, 1.6, 0], "orientation": [0, 0, 0, 1]}
    depth = max(1, min(20_000, limit // 2 - 8))  # deep, yet under the size limit
    return [
        "not json {",
        json.dumps({"t_us": "soon", "trackers": [good]}),
        json.dumps({"t_us": 1, "trackers": [{"role": "tail", "position": [0, 0, 0]}]}),
        json.dumps({"t_us": 1, "trackers": []}),
        "[" * depth + "]" * depth,
        json.dumps({"t_us": 10**30, "trackers": [good]}),
        json.dumps({"t_us": 1, "trackers": [{**good, "buttons": 1e400}]}).replace(
            "Infinity", "1e400"
        ),
        "x" * (limit + 1),
    ]


# --- per-session state ------------------------------------------------------------------------


@dataclass
class FaultRecord:
    kind: str
    session: int
    at_s: float
    ended_s: float | None = None
    recovered_s: float | None = None  # seconds from the fault's end to the next new frame
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class SessionState:
    index: int
    id: str
    offset: int  # start frame in the walk
    frames_seen: int = 0
    max_seq: int = -1
    first_frame_at: float | None = None
    last_frame_at: float | None = None
    longest_gap_s: float = 0.0
    longest_gap_at: float | None = None  # monotonic time the longest gap began
    gaps_from: float | None = None  # the soak's start: warm-up's first windows are not gaps
    stuck: list[dict[str, float]] = field(default_factory=list)
    sent: int = 0
    last_sent_at: float = 0.0
    replies: dict[str, int] = field(default_factory=dict)
    reconnects: int = 0
    closes: list[str] = field(default_factory=list)
    subscriber_frames: list[int] = field(default_factory=list)
    subscriber_errors: list[str] = field(default_factory=list)
    slow_windows: list[tuple[float, float]] = field(default_factory=list)
    waiting: list[FaultRecord] = field(default_factory=list)  # faults awaiting a new frame
    counters: dict[str, Any] = field(default_factory=dict)
    failure: str | None = None

    def saw_frame(self, seq: int, now: float) -> None:
        if seq <= self.max_seq:
            return
        self.max_seq = seq
        self.frames_seen += 1
        if self.first_frame_at is None:
            self.first_frame_at = now
        if self.gaps_from is not None:
            since = max(self.last_frame_at or self.gaps_from, self.gaps_from)
            if now - since > self.longest_gap_s:
                self.longest_gap_s, self.longest_gap_at = now - since, since
        self.last_frame_at = now
        for fault in self.waiting:
            if fault.ended_s is not None and fault.recovered_s is None:
                fault.recovered_s = max(0.0, now - fault.ended_s)
        self.waiting = [f for f in self.waiting if f.recovered_s is None]


class IngestApp:
    """One headset app: sends the walk at 90 Hz on its own clock, reconnects when closed."""

    def __init__(self, url: str, state: SessionState, frames: list[list[dict[str, Any]]]) -> None:
        self.url, self.state, self.frames = url, state, frames
        self.ws: ClientConnection | None = None
        self.hello: dict[str, Any] = {}
        self.clock_base_us = 1_000_000_000 + 7_000_000 * state.index
        self.clock_start = time.monotonic()
        self.last_t_us = 0
        self.paused = False  # while a fault injector owns the socket
        self._readers: set[asyncio.Task[None]] = set()

    def t_us(self) -> int:
        now = self.clock_base_us + int((time.monotonic() - self.clock_start) * 1e6)
        self.last_t_us = max(now, self.last_t_us + 1)
        return self.last_t_us

    def restart_clock(self) -> None:
        self.clock_base_us, self.clock_start, self.last_t_us = CLOCK_RESTART_US, time.monotonic(), 0

    def message(self, k: int) -> str:
        trackers = self.frames[(self.state.offset + k) % len(self.frames)]
        return json.dumps({"t_us": self.t_us(), "trackers": trackers})

    async def open(self) -> ClientConnection:
        ws = await bounded(connect(self.url, max_size=None, open_timeout=IO_TIMEOUT_S))
        hello = json.loads(await bounded(ws.recv()))
        if hello.get("type") != "hello":
            raise RuntimeError(f"ingest hello expected, got {hello}")
        self.hello = hello
        task = asyncio.create_task(self._read_replies(ws))
        self._readers.add(task)
        task.add_done_callback(self._readers.discard)
        return ws

    async def _read_replies(self, ws: ClientConnection) -> None:
        replies = self.state.replies
        with contextlib.suppress(WebSocketException, OSError, asyncio.CancelledError):
            async for raw in ws:
                try:
                    reason = str(json.loads(raw).get("reason", "?"))
                except ValueError:
                    reason = "unparsable reply"
                key = reason.split(":")[0][:60]
                replies[key] = replies.get(key, 0) + 1
        code = ws.close_code
        if code is not None and code != 1000:
            self.state.closes.append(f"{code} {ws.close_reason or ''}".strip())

    async def send(self, text: str) -> bool:
        """Send on the current socket; reopen it once if the server closed it."""
        for _ in range(2):
            try:
                if self.ws is None:
                    self.ws = await self.open()
                    self.state.reconnects += 1
                await bounded(self.ws.send(text))
                self.state.sent += 1
                self.state.last_sent_at = time.monotonic()
                return True
            except (WebSocketException, OSError, TimeoutError, RuntimeError):
                await self.drop()
        return False

    async def drop(self) -> None:
        ws, self.ws = self.ws, None
        if ws is not None:
            with contextlib.suppress(Exception):
                await bounded(ws.close(), 2.0)

    async def run(self, stop: asyncio.Event) -> None:
        self.ws = await self.open()
        period, k = 1.0 / RATE_HZ, 0
        next_at = time.monotonic()
        while not stop.is_set():
            if not self.paused:
                await self.send(self.message(k))
                k += 1
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                next_at = time.monotonic()  # fell behind: do not burst to catch up
        await self.drop()
        for task in list(self._readers):
            task.cancel()


async def subscriber(
    url: str, state: SessionState, slot: int, stop: asyncio.Event, slow: dict[int, float]
) -> None:
    """Reads binary frames; while `slow[slot]` lies in the future it stops reading."""
    while not stop.is_set():
        try:
            sock = await bounded(_small_buffer_socket(url))
            async with connect(
                url,
                sock=sock,
                max_size=None,
                max_queue=SUBSCRIBER_MAX_QUEUE,
                open_timeout=IO_TIMEOUT_S,
            ) as ws:
                await bounded(ws.recv())  # hello
                while not stop.is_set():
                    pause = slow.get(slot, 0.0) - time.monotonic()
                    if pause > 0:
                        await asyncio.sleep(min(pause, 0.5))
                        continue
                    try:
                        raw = await asyncio.wait_for(ws.recv(), 1.0)
                    except TimeoutError:
                        continue
                    if isinstance(raw, bytes) and len(raw) >= 16:
                        state.subscriber_frames[slot] += 1
                        state.saw_frame(SEQ.unpack_from(raw, 8)[0], time.monotonic())
        except (WebSocketException, OSError, TimeoutError) as exc:
            state.subscriber_errors.append(f"{slot}: {type(exc).__name__}: {exc}"[:160])
            await asyncio.sleep(0.5)


async def _small_buffer_socket(url: str) -> socket.socket:
    host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SUBSCRIBER_RCVBUF)
    sock.setblocking(False)
    try:
        await asyncio.get_running_loop().sock_connect(sock, (host, int(port)))
    except BaseException:
        sock.close()
        raise
    return sock


# --- faults -----------------------------------------------------------------------------------


class Soak:
    def __init__(self, args: argparse.Namespace, base: str, tokens: dict[str, str]) -> None:
        self.args, self.base, self.tokens = args, base, tokens
        self.rng = random.Random(args.seed)
        self.sessions: list[SessionState] = []
        self.apps: list[IngestApp] = []
        self.slow: list[dict[int, float]] = []
        self.faults: list[FaultRecord] = []
        self.t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self.t0

    async def inject(self, kind: str, s: int) -> FaultRecord:
        state, app = self.sessions[s], self.apps[s]
        record = FaultRecord(kind, s, round(self.now(), 3))
        state.waiting.append(record)
        if kind == "clock_restart":
            app.restart_clock()
        elif kind == "roaming":
            await self._roam(app, record)
        elif kind == "flood":
            await self._flood(app, record)
        elif kind == "malformed":
            await self._malformed(app, record)
        elif kind == "slow_subscriber":
            slot = self.rng.randrange(1, self.args.subscribers) if self.args.subscribers > 1 else 0
            until = time.monotonic() + SLOW_S
            self.slow[s][slot] = until
            state.slow_windows.append((time.monotonic(), until))
            record.detail["subscriber"] = slot
        record.ended_s = time.monotonic()
        self.faults.append(record)
        return record

    async def _roam(self, app: IngestApp, record: FaultRecord) -> None:
        """A new socket first (the app on its new network), then the old one goes away."""
        try:
            fresh = await app.open()
        except (WebSocketException, OSError, TimeoutError, RuntimeError) as exc:
            record.detail["error"] = f"{type(exc).__name__}: {exc}"
            return
        old, app.ws = app.ws, fresh
        if old is not None:
            with contextlib.suppress(Exception):
                await bounded(old.close(), 2.0)

    async def _flood(self, app: IngestApp, record: FaultRecord) -> None:
        app.paused = True
        try:
            sent = 0
            for k in range(FLOOD_MESSAGES):
                if not await app.send(app.message(k)):
                    break
                sent += 1
            record.detail["sent"] = sent
        finally:
            app.paused = False

    async def _malformed(self, app: IngestApp, record: FaultRecord) -> None:
        """Each bad message; the oversized one only once the others are answered (or the socket
        closed), since a server closing on it may discard messages it had not read yet."""
        limit = int(app.hello.get("max_message_bytes", 64 * 1024))
        *bad, oversized = malformed_messages(limit)
        app.paused = True
        try:
            before = sum(app.state.replies.values())
            for text in bad:
                await app.send(text)
            deadline = time.monotonic() + IO_TIMEOUT_S
            while time.monotonic() < deadline and app.ws is not None and app.ws.close_code is None:
                if sum(app.state.replies.values()) - before >= len(bad):
                    break
                await asyncio.sleep(0.05)
            record.detail["answered"] = sum(app.state.replies.values()) - before
            await app.send(oversized)
            record.detail["sent"] = len(bad) + 1
        finally:
            app.paused = False

    async def schedule(self, stop: asyncio.Event) -> None:
        k = 0
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), self.args.fault_every)
            if stop.is_set():
                return
            kind, s = FAULTS[k % len(FAULTS)], k % len(self.sessions)
            try:
                await bounded(self.inject(kind, s), 60.0)
            except TimeoutError:
                self.faults.append(FaultRecord(kind, s, self.now(), detail={"error": "timeout"}))
            k += 1

    async def watch(self, stop: asyncio.Event) -> None:
        """Marks stuck episodes: no new frame for STUCK_S while the app kept sending."""
        open_since: dict[int, float] = {}
        while not stop.is_set():
            now = time.monotonic()
            for st in self.sessions:
                last = st.last_frame_at or self.t0
                sending = now - st.last_sent_at < 1.0
                if now - last > STUCK_S and sending:
                    open_since.setdefault(st.index, last)
                elif st.index in open_since:
                    began = open_since.pop(st.index)
                    st.stuck.append({"from_s": began - self.t0, "for_s": now - began})
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.5)
        for index, began in open_since.items():
            self.sessions[index].stuck.append(
                {"from_s": began - self.t0, "for_s": time.monotonic() - began, "at_end": True}
            )


# --- server -----------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mib(pid: int) -> float | None:
    """RSS of the server and every process under it (its model processes), in MiB."""
    own = _own_rss_kib(pid)
    if own is None:
        return None
    return (own + sum(_own_rss_kib(c) or 0 for c in _descendants(pid))) / 1024


def cpu_seconds(pid: int) -> dict[str, float]:
    """CPU seconds so far: the server itself, the processes under it (model processes), and this
    load generator, which shares the machine's cores with them."""
    tick = os.sysconf("SC_CLK_TCK")

    def own(p: int) -> float:
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / tick  # utime + stime
        return 0.0

    mine = os.times()
    return {
        "server": own(pid),
        "model_processes": sum(own(c) for c in _descendants(pid)),
        "load_generator": mine.user + mine.system,
    }


def _cores_used(start: dict[str, float], end: dict[str, float], seconds: float) -> dict[str, float]:
    return {k: round((end[k] - start[k]) / seconds, 2) for k in start}


def _own_rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _descendants(pid: int) -> list[int]:
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)"
            parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        found += children
        todo += children
    return found


def start_server(port: int, args: argparse.Namespace, tokens: dict[str, str], log: Path) -> Any:
    env = dict(os.environ, S2STREAM_DATA_DIR=str(log.parent / "var"))
    env |= {f"S2STREAM_{role.upper()}_TOKEN": tok for role, tok in tokens.items()}
    cmd = [str(ROOT / ".venv" / "bin" / "s2stream"), "serve", "--port", str(port)]
    if args.checkpoint:
        cmd += ["--checkpoint", str(args.checkpoint)]
    with log.open("wb") as out:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)


async def wait_ready(http: httpx.AsyncClient, proc: Any, log: Path) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited {proc.returncode}: {log.read_text()[-2000:]}")
        with contextlib.suppress(httpx.HTTPError):
            if (await http.get("/healthz")).status_code == 200:
                return
        await asyncio.sleep(0.2)
    raise TimeoutError("server did not answer /healthz")


async def session_counters(http: httpx.AsyncClient, sid: str, token: str) -> dict[str, Any]:
    try:
        r = await http.get(f"/v1/sessions/{sid}", headers={"Authorization": f"Bearer {token}"})
        return dict(r.json()) if r.status_code == 200 else {"http_status": r.status_code}
    except (httpx.HTTPError, ValueError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


# --- report -----------------------------------------------------------------------------------


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "max": None}
    return {"p50": round(statistics.median(values), 3), "max": round(max(values), 3)}


def build_report(soak: Soak, extra: dict[str, Any]) -> dict[str, Any]:
    by_kind: dict[str, dict[str, Any]] = {}
    for kind in FAULTS:
        records = [f for f in soak.faults if f.kind == kind]
        times = [f.recovered_s for f in records if f.recovered_s is not None]
        by_kind[kind] = {
            "injected": len(records),
            "unrecovered": len(records) - len(times),
            "recovery_s": _stats(times),
        }
    sessions = [_session_report(st, soak) for st in soak.sessions]
    return {
        **extra,
        "server_settings": _server_settings(soak),
        "sessions": sessions,
        "stuck_sessions": [s["index"] for s in sessions if s["stuck"]],
        "faults": by_kind,
        "fault_log": [
            {
                "kind": f.kind,
                "session": f.session,
                "at_s": f.at_s,
                "recovered_s": None if f.recovered_s is None else round(f.recovered_s, 3),
                **f.detail,
            }
            for f in soak.faults
        ],
    }


def _server_settings(soak: Soak) -> dict[str, Any]:
    """What the server told its clients: the ingest limits, the sampler and the model."""
    hello = soak.apps[0].hello if soak.apps else {}
    counters = soak.sessions[0].counters if soak.sessions else {}
    return {
        "ingest_max_rate_hz": hello.get("max_rate_hz"),
        "max_message_bytes": hello.get("max_message_bytes"),
        "sampler": counters.get("sampler"),
        "model": counters.get("model"),
        "untrained": counters.get("untrained"),
    }


def _session_report(st: SessionState, soak: Soak) -> dict[str, Any]:
    counters = st.counters if isinstance(st.counters, dict) else {}
    frames, source = counters.get("frames", {}), counters.get("source", {})
    errors = {k: v for k, v in source.get("errors", {}).items() if v and k not in NOT_DROPS}
    ingest_dropped = sum(errors.values())
    mine = [f for f in soak.faults if f.session == st.index]
    flood = sum(f.detail.get("sent", 0) for f in mine if f.kind == "flood")
    malformed = sum(f.detail.get("sent", 0) for f in mine if f.kind == "malformed")
    # A restarted clock: each tracker's validator refuses `reanchor_after` samples in a row
    # before it re-anchors.
    restarts = sum(1 for f in mine if f.kind == "clock_restart")
    clock_samples = restarts * TRACKERS * ValidatorConfig().reanchor_after
    burst = int(float(soak.apps[st.index].hello.get("max_rate_hz", 0.0)) / 4)
    allowed_flood = max(0, flood - burst)
    return {
        "index": st.index,
        "id": st.id,
        "failure": st.failure,
        "frames_published": frames.get("published"),
        "frames_seen": st.frames_seen,
        "longest_gap_s": round(st.longest_gap_s, 3),
        "longest_gap_from_s": None
        if st.longest_gap_at is None
        else round(st.longest_gap_at - soak.t0, 1),
        "stuck": st.stuck,
        "ingest": {
            "sent": st.sent,
            "reconnects": st.reconnects,
            "replies": st.replies,
            "closes": st.closes[:10],
        },
        "subscribers": {"frames": st.subscriber_frames, "errors": st.subscriber_errors[:10]},
        "lost": {
            "dropped_backlog": frames.get("dropped_backlog"),
            "dropped_subscribers": frames.get("dropped_subscribers"),
            "assembler_dropped": frames.get("assembler_dropped"),
            # Frames assembled while a tracker was silent past `lost_ms` (not published; the
            # stream restarts after each such spell) and those restarts.
            "tracking_lost_frames": frames.get("invalid"),
            "stream_resets": frames.get("resets"),
            "ingest_rate_dropped_messages": source.get("rate_dropped"),
            "ingest_dropped_samples": errors,
        },
        # What the policy allows: a flood beyond the rate limit (less the bucket's quarter-second
        # burst), every malformed message, the samples before a restarted clock re-anchors, a
        # slow subscriber's queue overflow and backlog drops.
        "allowed": {
            "rate_limited_flood_messages": allowed_flood,
            "malformed_messages": malformed,
            "clock_restart_samples": clock_samples,
            "slow_subscriber_windows": len(st.slow_windows),
            "backlog": "any: the model keeps the newest windows",
        },
        "unexplained_ingest_dropped_samples": max(
            0, ingest_dropped - TRACKERS * (allowed_flood + malformed) - clock_samples
        ),
        "server": counters,
    }


# --- main -------------------------------------------------------------------------------------


async def soak(args: argparse.Namespace) -> dict[str, Any]:
    tokens = {role: secrets.token_urlsafe(16) for role in ("admin", "subscribe", "ingest")}
    port = args.port or free_port()
    extra: dict[str, Any] = {
        "settings": {
            "sessions": args.sessions,
            "subscribers": args.subscribers,
            "duration_s": args.duration,
            "fault_every_s": args.fault_every,
            "seed": args.seed,
            "port": port,
            "checkpoint": str(args.checkpoint or "checkpoints/s2fusion.pt (shipped)"),
            "rate_hz": RATE_HZ,
            "tokens": "admin, subscribe, ingest (auth path on)",
        },
        "load_before": os.getloadavg(),
    }
    base = f"http://127.0.0.1:{port}"
    scratch = Path(tempfile.mkdtemp(prefix="s2soak-"))
    log = scratch / "server.log"
    proc = start_server(port, args, tokens, log)
    extra["server_log"] = str(log)
    runner = Soak(args, base, tokens)
    stop = asyncio.Event()
    tasks: list[asyncio.Task[Any]] = []
    try:
        async with httpx.AsyncClient(base_url=base, timeout=IO_TIMEOUT_S) as http:
            await wait_ready(http, proc, log)
            await _create_sessions(runner, http, args)
            tasks = _start_clients(runner, stop)
            await _warm_up(runner)
            extra["rss_start_mib"] = rss_mib(proc.pid)
            cpu_start = cpu_seconds(proc.pid)
            runner.t0 = time.monotonic()
            for st in runner.sessions:
                st.gaps_from = runner.t0
            series: list[tuple[float, float | None]] = []
            tasks += [
                asyncio.create_task(runner.schedule(stop)),
                asyncio.create_task(runner.watch(stop)),
                asyncio.create_task(_sample_rss(proc.pid, runner.t0, series, stop)),
            ]
            await _run_for(args.duration, tasks, proc)
            extra["rss_end_mib"] = rss_mib(proc.pid)
            extra["cpu_cores_used"] = _cores_used(cpu_start, cpu_seconds(proc.pid), args.duration)
            extra["rss_series_mib"] = [[round(t, 1), m] for t, m in series]
            extra["rss_settled_mib"] = _settled(series, args.settle)
            stop.set()
            await _finish(tasks)
            for st in runner.sessions:
                st.counters = await session_counters(http, st.id, tokens["subscribe"])
    except Exception as exc:  # the report says what failed; it is written regardless
        extra["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        stop.set()
        await _finish(tasks)
        extra["server_exit"] = _stop_server(proc)
    start, end = extra.get("rss_start_mib"), extra.get("rss_end_mib")
    settled = extra.get("rss_settled_mib")
    if start and end:
        extra["rss_growth_from_warm_up_pct"] = round(100 * (end - start) / start, 2)
    if settled and end:
        extra["rss_growth_pct"] = round(100 * (end - settled) / settled, 2)
    extra["load_after"] = os.getloadavg()
    return build_report(runner, extra)


async def _create_sessions(runner: Soak, http: httpx.AsyncClient, args: argparse.Namespace) -> None:
    frames = demo_frames()
    admin = {"Authorization": f"Bearer {runner.tokens['admin']}"}
    for i in range(args.sessions):
        body = {"source": "ingest:", "name": f"soak-{i}"}
        r = await http.post("/v1/sessions", json=body, headers=admin)
        if r.status_code != 201:
            raise RuntimeError(f"POST /v1/sessions: {r.status_code} {r.text[:300]}")
        sid = str(r.json()["id"])
        offset = (i * len(frames)) // max(1, args.sessions)
        st = SessionState(i, sid, offset, subscriber_frames=[0] * args.subscribers)
        runner.sessions.append(st)
        ws_base = runner.base.replace("http", "ws", 1) + f"/v1/sessions/{sid}"
        runner.apps.append(
            IngestApp(f"{ws_base}/ingest?token={runner.tokens['ingest']}", st, frames)
        )
        runner.slow.append({})


def _start_clients(runner: Soak, stop: asyncio.Event) -> list[asyncio.Task[Any]]:
    tasks: list[asyncio.Task[Any]] = []
    sub = runner.tokens["subscribe"]
    for st, app, slow in zip(runner.sessions, runner.apps, runner.slow, strict=True):
        url = f"{app.url.rsplit('/ingest', 1)[0]}/pose?format=binary&token={sub}"
        tasks.append(asyncio.create_task(_guarded(st, app.run(stop))))
        tasks += [
            asyncio.create_task(_guarded(st, subscriber(url, st, k, stop, slow)))
            for k in range(len(st.subscriber_frames))
        ]
    return tasks


async def _guarded(st: SessionState, aw: Awaitable[None]) -> None:
    try:
        await aw
    except asyncio.CancelledError:
        raise
    except Exception as exc:
        st.failure = f"{type(exc).__name__}: {exc}"[:300]


async def _warm_up(runner: Soak) -> None:
    """Until every session has published a frame (the model is loaded and warm), bounded."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if all(st.first_frame_at is not None or st.failure for st in runner.sessions):
            return
        await asyncio.sleep(0.5)


async def _sample_rss(
    pid: int, t0: float, series: list[tuple[float, float | None]], stop: asyncio.Event
) -> None:
    """The server's RSS every RSS_EVERY_S, so a report shows a trend, not two points."""
    while not stop.is_set():
        series.append((time.monotonic() - t0, rss_mib(pid)))
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), RSS_EVERY_S)


def _settled(series: list[tuple[float, float | None]], settle_s: float) -> float | None:
    """RSS once the service's bounded buffers have filled (resume frames, recent samples,
    latency windows: the longest is a minute), the baseline that growth is measured from."""
    after = [m for t, m in series if t >= settle_s and m is not None]
    return after[0] if after else None


async def _run_for(duration: float, tasks: list[asyncio.Task[Any]], proc: Any) -> None:
    deadline = time.monotonic() + duration
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited {proc.returncode} during the soak")
        await asyncio.sleep(min(1.0, max(0.0, deadline - time.monotonic())))


async def _finish(tasks: list[asyncio.Task[Any]]) -> None:
    pending = [t for t in tasks if not t.done()]
    if pending:
        _, still = await asyncio.wait(pending, timeout=IO_TIMEOUT_S)
        for t in still:
            t.cancel()
        if still:
            await asyncio.wait(still, timeout=IO_TIMEOUT_S)


def _stop_server(proc: Any) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return int(proc.wait(timeout=30))
        except subprocess.TimeoutExpired:
            proc.kill()
            return int(proc.wait(timeout=10))
    return int(proc.returncode)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--subscribers", type=int, default=4)
    p.add_argument("--duration", type=float, default=600.0, help="seconds after warm-up")
    p.add_argument(
        "--settle",
        type=float,
        default=60.0,
        help="seconds into the soak at which RSS growth starts to count (bounded buffers full)",
    )
    p.add_argument("--fault-every", type=float, default=30.0, help="seconds between faults")
    p.add_argument("--port", type=int, default=0, help="0: a free port")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    p.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped model")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.sessions < 1 or args.subscribers < 1 or args.duration <= 0 or args.fault_every <= 0:
        p.error("sessions, subscribers, duration and fault-every must be positive")
    report: dict[str, Any]
    try:
        report = asyncio.run(soak(args))
    except BaseException as exc:  # even Ctrl+C leaves a report
        report = {"error": f"{type(exc).__name__}: {exc}"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(json.dumps(report, indent=2, default=str))
    return 1 if "error" in report else 0


if __name__ == "__main__":
    sys.exit(main())
