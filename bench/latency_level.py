"""One level of bench/latency.py: N sessions on a running server, each with its own subscriber.

Sessions are created one after another, each after a random wait of up to `stagger_frames`
frame periods (so their windows fall due at unrelated moments, and batching gets no free ride),
each subscribed (binary, world positions) as soon as it exists. A POST refused with 503 (admission
control) is counted and the level goes on with the sessions it got. Once all exist: the warm-up
(the model's first window and the probe recordings of `bench.latency_pairing`), then the measured
seconds, during which every session object (and the stride gauge of /metrics) is sampled.
Everything the report needs is kept raw; `bench.latency_report` turns it into figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench.latency_inputs import BenchInput
from bench.latency_server import Server, process_cpu_s, thread_cpu_s
from service.client import PoseStream, ServiceError

NS = 1_000_000_000
STRIDE_GAUGE = "s2stream_session_stride{"


@dataclass(frozen=True)
class Timing:
    warmup_s: float
    seconds: float
    probe_s: float = 2.0
    stagger_frames: float = 6.0
    sample_every_s: float = 2.0


@dataclass(frozen=True)
class Player:
    """The replay options of every session's `replay+hid:` source (the seed is per session)."""

    jitter_ms: float = 3.0

    def url(self, inp: BenchInput, seed: int) -> str:
        return f"replay+hid:{inp.path}?loop=1&jitter_ms={self.jitter_ms:g}&seed={seed}"


@dataclass
class FrameLog:
    """Every frame one subscriber received, field by field."""

    rows: list[tuple[int, ...]] = field(default_factory=list)
    joints: list[np.ndarray] = field(default_factory=list)
    events: list[tuple[int, dict[str, Any]]] = field(default_factory=list)  # (receive ns, event)
    closed: str | None = None  # why the stream ended early, if it did

    COLUMNS = (
        "seq", "t_capture_ns", "t_assembled_ns", "t_model_start_ns", "t_model_end_ns",
        "t_publish_ns", "t_receive_ns", "flags", "stride",
    )  # fmt: skip

    def column(self, name: str) -> np.ndarray:
        i = self.COLUMNS.index(name)
        return np.array([r[i] for r in self.rows], dtype=np.int64)

    def joint_array(self) -> np.ndarray:
        return np.stack(self.joints) if self.joints else np.zeros((0, 22, 3))


@dataclass
class SessionRun:
    index: int
    input: BenchInput
    seed: int
    session_id: str
    create_ms: float  # how long the POST took
    frames: FrameLog = field(default_factory=FrameLog)
    info_start: dict[str, Any] = field(default_factory=dict)  # the session object at warm-up end
    info_end: dict[str, Any] = field(default_factory=dict)  # … and at the end
    samples: list[dict[str, Any]] = field(default_factory=list)  # sampled session objects
    probe: str | None = None  # the probe recording's file name
    probe_error: str | None = None


@dataclass(frozen=True)
class Snapshot:
    """The server at one moment: CPU seconds (process, per thread) and /v1/status."""

    t_ns: int
    cpu_s: float
    threads: dict[int, tuple[str, float]]
    status: dict[str, Any]


@dataclass
class LevelRun:
    label: str
    requested: int
    sampler: dict[str, Any]
    sessions: list[SessionRun] = field(default_factory=list)
    refused_503: int = 0
    create_errors: list[str] = field(default_factory=list)
    start: Snapshot | None = None  # at the end of the warm-up
    end: Snapshot | None = None
    gauge: list[dict[str, float]] = field(default_factory=list)
    loadavg_before: tuple[float, float, float] = (0.0, 0.0, 0.0)
    loadavg_after: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def warm_ns(self) -> int:
        return self.start.t_ns if self.start else 0

    @property
    def measured_s(self) -> float:
        return (self.end.t_ns - self.start.t_ns) / NS if self.start and self.end else 0.0


def run_level(
    server: Server,
    label: str,
    inputs: list[tuple[BenchInput, int]],
    *,
    sampler: dict[str, Any],
    scene: str,
    player: Player,
    timing: Timing,
    rng: np.random.Generator,
) -> LevelRun:
    """Run one level: `inputs` is one (input, seed) per session."""
    run = LevelRun(label, len(inputs), sampler, loadavg_before=os.getloadavg())
    asyncio.run(_level(server, run, inputs, scene, player, timing, rng))
    run.loadavg_after = os.getloadavg()
    return run


async def _level(
    server: Server,
    run: LevelRun,
    inputs: list[tuple[BenchInput, int]],
    scene: str,
    player: Player,
    timing: Timing,
    rng: np.random.Generator,
) -> None:
    rest = server.rest
    subscribers: list[asyncio.Task[None]] = []
    try:
        for i, (inp, seed) in enumerate(inputs):
            if i:
                await asyncio.sleep(rng.uniform(0, timing.stagger_frames) / 30.0)
            body = {"source": player.url(inp, seed), "scene": scene, "sampler": run.sampler,
                    "name": f"bench-{i}"}  # fmt: skip
            t_post = time.monotonic_ns()
            try:
                created = await asyncio.to_thread(rest.create_session, body)
            except ServiceError as exc:
                if exc.status != 503:
                    run.create_errors.append(str(exc))
                run.refused_503 += exc.status == 503
                continue
            s = SessionRun(i, inp, seed, created["id"], (time.monotonic_ns() - t_post) / 1e6)
            run.sessions.append(s)
            subscribers.append(asyncio.create_task(subscribe(rest.ws_url(s.session_id), s.frames)))
        t_all = time.monotonic()
        await _sleep_until(t_all + timing.warmup_s - timing.probe_s - 0.5)
        await _probes(server, run, start=True)
        await _sleep_until(t_all + timing.warmup_s - 0.5)
        await _probes(server, run, start=False)
        await _sleep_until(t_all + timing.warmup_s)
        await _snapshot(server, run, first=True)
        stop = t_all + timing.warmup_s + timing.seconds
        while time.monotonic() + timing.sample_every_s < stop:
            await asyncio.sleep(timing.sample_every_s)
            await _sample(server, run)
        await _sleep_until(stop)
        await _snapshot(server, run, first=False)
    finally:
        for task in subscribers:
            task.cancel()
        await asyncio.gather(*subscribers, return_exceptions=True)
        for s in run.sessions:
            with contextlib.suppress(ServiceError, OSError):
                await asyncio.to_thread(rest.delete_session, s.session_id)


async def _sleep_until(t: float) -> None:
    await asyncio.sleep(max(0.0, t - time.monotonic()))


async def subscribe(url: str, log: FrameLog, *, from_start: bool = False) -> None:
    """Every frame of one binary stream (world positions) into `log`, until it closes;
    `from_start`: from seq 0 on (the session's resume buffer), not only frames sent after the
    handshake."""
    stream = PoseStream(url, format="binary", positions=True, reconnect=False)
    if from_start:
        stream.last_seq = -1  # the handshake then asks for from_seq=0
    try:
        async with stream:
            seen = 0
            async for f in stream:
                now = time.monotonic_ns()
                log.rows.append(
                    (f.seq, f.t_capture_ns, f.t_assembled_ns, f.t_model_start_ns,
                     f.t_model_end_ns, f.t_publish_ns, now, f.flags, getattr(f, "stride", 1))
                )  # fmt: skip
                log.joints.append(
                    np.full((22, 3), np.nan) if f.joints is None else np.asarray(f.joints)
                )
                if len(stream.events) > seen:
                    log.events += [(now, e) for e in stream.events[seen:]]
                    seen = len(stream.events)
            log.events += [(time.monotonic_ns(), e) for e in stream.events[seen:]]
            log.closed = f"stream closed (code {stream.close_code})"
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # the level goes on; the report says this stream ended early
        log.closed = f"{type(exc).__name__}: {exc}"


async def _probes(server: Server, run: LevelRun, *, start: bool) -> None:
    async def one(s: SessionRun) -> None:
        path = f"/v1/sessions/{s.session_id}/recording"
        try:
            if start:
                body = {"name": f"probe-{s.session_id}.mcap"}
                info = await asyncio.to_thread(server.rest.request, "POST", path, body)
                s.probe = str(info["name"])
            elif s.probe is not None:
                await asyncio.to_thread(server.rest.request, "DELETE", path)
        except (ServiceError, OSError, KeyError) as exc:
            s.probe_error = f"{'start' if start else 'stop'}: {exc}"

    await asyncio.gather(*(one(s) for s in run.sessions))


async def _snapshot(server: Server, run: LevelRun, *, first: bool) -> None:
    t, cpu, threads = time.monotonic_ns(), process_cpu_s(server.pid), thread_cpu_s(server.pid)
    status = await asyncio.to_thread(server.status)
    infos = await asyncio.gather(*(_info(server, s) for s in run.sessions))
    for s, info in zip(run.sessions, infos, strict=True):
        if first:
            s.info_start = info
        else:
            s.info_end = info
    snap = Snapshot(t, cpu, threads, status)
    if first:
        run.start = snap
    else:
        run.end = snap


async def _sample(server: Server, run: LevelRun) -> None:
    infos = await asyncio.gather(*(_info(server, s) for s in run.sessions))
    for s, info in zip(run.sessions, infos, strict=True):
        if info:
            s.samples.append(info)
    with contextlib.suppress(OSError):
        text = await asyncio.to_thread(server.metrics_text)
        run.gauge.append(_stride_gauge(text))


async def _info(server: Server, s: SessionRun) -> dict[str, Any]:
    try:
        return await asyncio.to_thread(server.rest.session, s.session_id)
    except (ServiceError, OSError):
        return {}


def _stride_gauge(text: str) -> dict[str, float]:
    """session id → the `s2stream_session_stride` gauge (absent from an older server)."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith(STRIDE_GAUGE):
            labels, _, value = line.rpartition(" ")
            sid = labels.split('session="', 1)[1].split('"', 1)[0] if 'session="' in labels else ""
            with contextlib.suppress(ValueError):
                out[sid] = float(value)
    return out
