"""Prometheus metrics and the dashboard's rolling statistics, one `Metrics` per app.

Two kinds of figures:
- events, observed as they happen: the per-stage and end-to-end latency histograms and the model
  window time (`observe_published` when the hub takes a frame, `observe_sent` when a WebSocket
  sends it). Stages follow the frame's host timestamps: capture→assembled, assembled→model_start
  (queued for the model), model_start→model_end (the window), model_end→publish (the send, per
  subscriber); end-to-end is t_capture→t_publish (docs/protocol.md §4.2), so it needs a subscriber.
- state, read at scrape time from the live sessions (`SessionCollector`): frames published and
  dropped by reason, tracker samples and errors by kind, the model window's fill, subscribers,
  device connected, session state, and each OSC output's frames sent, rate-skipped and failed.
  The sessions already count these; reading them keeps one source of truth.

`RollingLatency` keeps the last minute of stage latencies for `/v1/stats` (p50/p99), which the
dashboard polls; Prometheus users compute the same from the histograms.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from drivers.ingest import ingest_status
from service import __version__
from service.responses import SessionStatsRow, StageLatency, StatsView, WorkerStats
from service.schemas import SessionState
from service.wire import PublishedFrame

if TYPE_CHECKING:
    from service.backend import ModelBackend
    from service.manager import SessionManager
    from service.session import Session

STAGES = ("capture_to_assembled", "assembled_to_model_start", "model_start_to_model_end")
SEND_STAGE = "model_end_to_publish"
ALL_STAGES = (*STAGES, SEND_STAGE, "end_to_end")
# Seconds: fine steps where a 30 Hz stream lives (a few ms to a few hundred), coarse beyond.
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.033, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3,
                   0.5, 0.75, 1.0, 2.0, 5.0)  # fmt: skip
WINDOW_S = 60.0
FPS_WINDOW_S = 5.0


class RollingLatency:
    """Stage latencies (ms) of the last `window_s` seconds, bounded in memory.

    Written and read on the event loop (hub publish, WebSocket send, `/v1/stats`); the lock
    keeps it safe should a caller ever read it from another thread.
    """

    def __init__(self, window_s: float = WINDOW_S, max_items: int = 20_000) -> None:
        self.window_ns = int(window_s * 1e9)
        self._items: dict[str, deque[tuple[int, float]]] = {
            s: deque(maxlen=max_items) for s in ALL_STAGES
        }
        self._lock = threading.Lock()

    def add(self, stage: str, t_ns: int, value_ms: float) -> None:
        with self._lock:
            self._items[stage].append((t_ns, value_ms))

    def summary(self, now_ns: int | None = None) -> dict[str, dict[str, float | int | None]]:
        now = time.monotonic_ns() if now_ns is None else now_ns
        out: dict[str, dict[str, float | int | None]] = {}
        with self._lock:
            for stage, items in self._items.items():
                while items and now - items[0][0] > self.window_ns:
                    items.popleft()
                values = np.fromiter((v for _, v in items), dtype=np.float64, count=len(items))
                out[stage] = _percentiles(values)
        return out


def _percentiles(values: np.ndarray) -> dict[str, float | int | None]:
    if values.size == 0:
        return {"p50": None, "p99": None, "n": 0}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "n": int(values.size)}


class PublishRate:
    """Frames published per second per session, over the last few seconds."""

    def __init__(self, window_s: float = FPS_WINDOW_S) -> None:
        self.window_ns = int(window_s * 1e9)
        self._times: dict[str, deque[int]] = {}

    def add(self, session_id: str, t_ns: int) -> None:
        self._times.setdefault(session_id, deque(maxlen=4096)).append(t_ns)

    def fps(self, session_id: str, now_ns: int | None = None) -> float:
        now = time.monotonic_ns() if now_ns is None else now_ns
        times = self._times.get(session_id)
        if not times:
            return 0.0
        while times and now - times[0] > self.window_ns:
            times.popleft()
        return round(len(times) / (self.window_ns / 1e9), 2)

    def forget(self, keep: Iterable[str]) -> None:
        for sid in set(self._times) - set(keep):
            del self._times[sid]


class Metrics:
    """The app's registry and its event instruments; sessions call the `observe_*` hooks."""

    def __init__(self, manager: SessionManager | None = None) -> None:
        self.registry = CollectorRegistry()
        self.stage = Histogram(
            "s2stream_stage_latency_seconds",
            "Latency of one pipeline stage of a published frame",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.end_to_end = Histogram(
            "s2stream_end_to_end_latency_seconds",
            "t_capture (host receive of the newest tracker sample used) to t_publish (the send)",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.model_window = Histogram(
            "s2stream_model_window_seconds",
            "Wall time of one model forward pass (a window, possibly batched across sessions)",
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.frames_sent = Counter(
            "s2stream_frames_sent",
            "Frames sent to WebSocket subscribers (all sessions, all subscribers)",
            registry=self.registry,
        )
        self.encode_errors = Counter(
            "s2stream_frames_encode_errors",
            "Frames skipped for a subscriber because they could not be encoded",
            registry=self.registry,
        )
        self.rolling = RollingLatency()
        self.rate = PublishRate()
        if manager is not None:
            self.registry.register(SessionCollector(manager))

    def observe_published(self, session_id: str, frames: list[PublishedFrame]) -> None:
        """One model window's frames, handed to the hub (on the loop)."""
        if not frames:
            return
        now = time.monotonic_ns()
        first = frames[0]
        self.model_window.observe((first.t_model_end_ns - first.t_model_start_ns) / 1e9)
        for f in frames:
            self.rate.add(session_id, now)
            spans = (
                f.t_assembled_ns - f.t_capture_ns,
                f.t_model_start_ns - f.t_assembled_ns,
                f.t_model_end_ns - f.t_model_start_ns,
            )
            for stage, ns in zip(STAGES, spans, strict=True):
                self.stage.labels(stage).observe(ns / 1e9)
                self.rolling.add(stage, now, ns / 1e6)

    def observe_sent(self, frame: PublishedFrame, t_publish_ns: int) -> None:
        """One frame sent to one subscriber."""
        publish_ns = t_publish_ns - frame.t_model_end_ns
        total_ns = t_publish_ns - frame.t_capture_ns
        self.stage.labels(SEND_STAGE).observe(publish_ns / 1e9)
        self.end_to_end.observe(total_ns / 1e9)
        self.rolling.add(SEND_STAGE, t_publish_ns, publish_ns / 1e6)
        self.rolling.add("end_to_end", t_publish_ns, total_ns / 1e6)
        self.frames_sent.inc()


def drops_by_reason(session: Session) -> dict[str, int]:
    """Every place a frame or sample can be dropped, with the session's own counters."""
    a = session.assembler.stats
    return {
        "model_backlog": session.job.stats.dropped_backlog,
        "model_unavailable": session.job.stats.dropped_model,
        "subscriber_queue": session.hub.dropped,
        "max_rate": session.hub.rate_skipped,
        "tracking_invalid": session.frames_invalid,
        "assembler_duplicate": a.duplicate,
        "assembler_out_of_order": a.out_of_order,
        "assembler_non_finite": a.non_finite,
    }


class SessionCollector(Collector):
    """Per-session state, read from the live sessions at scrape time."""

    def __init__(self, manager: SessionManager) -> None:
        self.manager = manager

    def collect(self) -> Iterator[Metric]:
        sessions = list(self.manager.sessions.values())
        yield from _build_info(self.manager)
        yield from _worker_families(self.manager)
        fams = _SessionFamilies()
        for s in sessions:
            fams.add(s)
        yield from fams.all()


def _build_info(manager: SessionManager) -> Iterator[Metric]:
    info = GaugeMetricFamily(
        "s2stream_build_info",
        "Software version and default model (config and checkpoint name)",
        labels=["version", "model_config", "checkpoint"],
    )
    config, name, untrained = "none", "none", 0.0
    if manager.started:
        d = manager.models.default().describe()
        config, name, untrained = d.config, d.name, float(d.untrained)
    info.add_metric([__version__, config, name], 1.0)
    yield info
    ready = GaugeMetricFamily("s2stream_ready", "1 once the model and scenes are loaded")
    ready.add_metric([], 1.0 if manager.started else 0.0)
    yield ready
    flag = GaugeMetricFamily("s2stream_model_untrained", "1 when the model has random weights")
    flag.add_metric([], untrained)
    yield flag


def _worker_families(manager: SessionManager) -> Iterator[Metric]:
    w = manager.worker
    passes = CounterMetricFamily("s2stream_model_forward_passes", "Batched forward passes")
    passes.add_metric([], w.batches)
    windows = CounterMetricFamily("s2stream_model_windows", "Session windows run by the model")
    windows.add_metric([], w.windows)
    busy = CounterMetricFamily("s2stream_model_busy_seconds", "Time the model worker computed")
    busy.add_metric([], w.busy_s)
    count = GaugeMetricFamily("s2stream_sessions", "Sessions open")
    count.add_metric([], len(manager.sessions))
    cost = GaugeMetricFamily(
        "s2stream_model_window_ms", "Model time of one window (moving average; admission uses it)"
    )
    cost.add_metric([], w.window_ms)
    load = GaugeMetricFamily("s2stream_model_load", "Busy share of the model workers (0 to 1)")
    load.add_metric([], w.load)
    yield from (passes, windows, busy, count, cost, load)
    yield from _backend_families(w.backend)


def _backend_families(backend: ModelBackend) -> Iterator[Metric]:
    up = GaugeMetricFamily(
        "s2stream_model_backend_up", "1 while the model backend can run windows", labels=["backend"]
    )
    up.add_metric([backend.name], 0.0 if backend.health() else 1.0)
    yield up
    stats = getattr(backend, "stats", None)  # the Ray backend counts its replicas' work
    if stats is None:
        return
    retries = CounterMetricFamily(
        "s2stream_model_retries", "Model calls retried after a fault of where they ran"
    )
    retries.add_metric([], stats.retries)
    served = CounterMetricFamily(
        "s2stream_model_replica_windows", "Windows each model replica served", labels=["replica"]
    )
    for replica, n in sorted(stats.replica_windows.items()):
        served.add_metric([replica[:12]], n)
    yield from (retries, served)


class _SessionFamilies:
    def __init__(self) -> None:
        sl = ["session", "name"]
        self.published = CounterMetricFamily(
            "s2stream_frames_published", "Frames published by a session", labels=sl
        )
        self.dropped = CounterMetricFamily(
            "s2stream_frames_dropped",
            "Frames or samples dropped, by reason",
            labels=[*sl, "reason"],
        )
        self.samples = CounterMetricFamily(
            "s2stream_tracker_samples", "Tracker samples received", labels=[*sl, "source"]
        )
        self.errors = CounterMetricFamily(
            "s2stream_tracker_errors", "Source faults by kind", labels=[*sl, "source", "kind"]
        )
        self.reconnects = CounterMetricFamily(
            "s2stream_source_reconnects", "Source reconnects", labels=[*sl, "source"]
        )
        self.reanchors = CounterMetricFamily(
            "s2stream_clock_reanchors",
            "Times a tracker's time base restarted (reconnect, device clock jump)",
            labels=sl,
        )
        # Ingest sessions only: the app's open sockets and its messages over ingest_max_rate_hz.
        self.ingest_connections = GaugeMetricFamily(
            "s2stream_ingest_connections", "Ingest WebSockets open to the session", labels=sl
        )
        self.ingest_dropped = CounterMetricFamily(
            "s2stream_ingest_rate_dropped",
            "Ingest messages dropped unparsed over ingest_max_rate_hz",
            labels=sl,
        )
        self.connected = GaugeMetricFamily(
            "s2stream_device_connected", "1 while the session's source is connected", labels=sl
        )
        self.window_fill = GaugeMetricFamily(
            "s2stream_window_fill_ratio",
            "Share of the session's model window holding frames",
            labels=sl,
        )
        self.subs = GaugeMetricFamily(
            "s2stream_subscribers", "Pose WebSocket subscribers", labels=sl
        )
        self.state = GaugeMetricFamily(
            "s2stream_session_state", "1 for the session's current state", labels=[*sl, "state"]
        )
        self.stride = GaugeMetricFamily(
            "s2stream_session_stride",
            "Frames each model window publishes now (raised above the requested one under load)",
            labels=sl,
        )
        ol = [*sl, "kind", "destination"]
        self.output_sent = CounterMetricFamily(
            "s2stream_output_frames_sent", "Frames sent by an OSC output", labels=ol
        )
        self.output_skipped = CounterMetricFamily(
            "s2stream_output_frames_skipped",
            "Frames an OSC output left out to keep to its rate_hz",
            labels=ol,
        )
        self.output_errors = CounterMetricFamily(
            "s2stream_output_send_errors",
            "Frames an OSC output failed to send (e.g. no receiver: connection refused)",
            labels=ol,
        )
        self.output_enabled = GaugeMetricFamily(
            "s2stream_output_enabled", "1 while the OSC output is enabled", labels=ol
        )

    def add(self, s: Session) -> None:
        sl = [s.id, s.config.name]
        st = s.source.status
        url = s.config.source_url.partition("?")[0]
        self.published.add_metric(sl, s.hub.published)
        for reason, n in drops_by_reason(s).items():
            self.dropped.add_metric([*sl, reason], n)
        self.samples.add_metric([*sl, url], st.samples)
        for kind, n in st.errors.items():
            self.errors.add_metric([*sl, url, kind.value], n)
        self.reconnects.add_metric([*sl, url], st.reconnects)
        self.reanchors.add_metric(sl, s.assembler.stats.clock_reanchors)
        ingest = ingest_status(s.source)
        if ingest:
            self.ingest_connections.add_metric(sl, ingest["connections"])
            self.ingest_dropped.add_metric(sl, ingest["rate_dropped"])
        self.connected.add_metric(sl, 1.0 if st.connected else 0.0)
        self.window_fill.add_metric(sl, s.job.window_fill)
        self.subs.add_metric(sl, s.hub.subscribers)
        for state in SessionState:
            self.state.add_metric([*sl, state.value], 1.0 if s.state is state else 0.0)
        self.stride.add_metric(sl, s.job.stride)
        for out in s.outputs:
            ol = [*sl, out.kind, out.destination]
            self.output_sent.add_metric(ol, out.stats.frames_sent)
            self.output_skipped.add_metric(ol, out.stats.frames_skipped_rate)
            self.output_errors.add_metric(ol, out.stats.send_errors)
            self.output_enabled.add_metric(ol, 1.0 if out.spec.enabled else 0.0)

    def all(self) -> Iterator[Metric]:
        yield from (
            self.published,
            self.dropped,
            self.samples,
            self.errors,
            self.reconnects,
            self.reanchors,
            self.ingest_connections,
            self.ingest_dropped,
            self.connected,
            self.window_fill,
            self.subs,
            self.state,
            self.stride,
            self.output_sent,
            self.output_skipped,
            self.output_errors,
            self.output_enabled,
        )


def session_stats(metrics: Metrics, manager: SessionManager) -> StatsView:
    """What the dashboard shows: rolling latency, and a row per session."""
    now = time.monotonic_ns()
    metrics.rate.forget(manager.sessions)
    w = manager.worker
    return StatsView(
        monotonic_ns=now,
        window_s=WINDOW_S,
        latency_ms=StageLatency.model_validate(metrics.rolling.summary(now)),
        sessions=[_stats_row(metrics, s, now) for s in manager.sessions.values()],
        worker=WorkerStats(
            forward_passes=w.batches,
            windows=w.windows,
            busy_s=round(w.busy_s, 3),
            window_ms=round(w.window_ms, 2),
            load=round(w.load, 3),
        ),
    )


def _stats_row(metrics: Metrics, s: Session, now_ns: int) -> SessionStatsRow:
    st = s.source.status
    return SessionStatsRow(
        id=s.id,
        name=s.config.name,
        source=s.config.source_url,
        state=s.state,
        reason=s.reason,
        fps=metrics.rate.fps(s.id, now_ns),
        published=s.hub.published,
        stride=s.job.stride,
        stride_requested=s.job.base_stride,
        drops=drops_by_reason(s),
        subscribers=s.hub.subscribers,
        connected=st.connected,
        samples=st.samples,
        errors={k.value: v for k, v in st.errors.items()},
        reconnects=st.reconnects,
        last_error=st.last_error,
        window_fill=round(s.job.window_fill, 3),
        scene=s.config.scene_id,
        untrained=s.config.model.untrained,
    )
