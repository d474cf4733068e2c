"""`Session`: one tracker source through to one pose stream.

A session owns its source, frame assembler, model job (sampler state, run by the shared
`ModelWorker`; the sampler's window is the only store of the recent frames), hub and optional
recorder, and runs as its own asyncio task: a fault in one session (its source dies, its model
window fails) changes only its own state, never another's.

States: starting → live; `degraded` while the source is disconnected (drivers retry with
back-off and the session recovers by itself); `tracking_lost` once a tracker is silent past the
assembler's timeout (no frames are published, no motion is invented; the stream restarts fresh when
tracking returns); `ended` when a finite source (a replay) is exhausted; `failed` on an error that
cannot recover; `closed` after DELETE or shutdown. Changes are broadcast to subscribers.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.assembler import AssembledFrame, AssemblerConfig, FrameAssembler, Tick
from drivers.base import TrackerSample, TrackerSource
from drivers.calibration import Calibration, calibrate, rest_stature
from drivers.clock import ClockOffsetEstimator
from drivers.ingest import IngestSource, ingest_status
from drivers.pump import pump
from model.body_scale import BodyScale, StatureEstimator
from model.config import SamplerConfig
from model.sampler import StreamingSampler as SessionSampler
from model.scene import Scene
from replay import schemas as sc
from replay.recorder import Recorder, RecorderState
from replay.source import ReplaySource
from service import __version__
from service.hub import Hub
from service.logging import session_context
from service.models import LoadedModel
from service.outputs import OscOutput
from service.responses import (
    BodyInfo,
    CalibrationInfo,
    FrameCounters,
    RecordingStatus,
    SamplerStatus,
    SessionStatus,
    SourceStatus,
    SubscriberStats,
)
from service.schemas import SessionState
from service.wire import FrameFlag, PublishedFrame
from service.worker import ModelJob, ModelWorker

log = logging.getLogger(__name__)
RECENT_SAMPLES_S = 10.0  # raw samples kept for a calibration capture


@dataclass
class SessionConfig:
    source_url: str
    model: LoadedModel
    scene: Scene | None
    scene_id: str | None
    scene_hash: str = ""  # the scene's content hash, computed once by the scene store
    sampling: SamplerConfig | None = None  # None: the checkpoint's own
    seed: int = 0
    latency_budget_ms: float | None = None  # None: the worker's (the latency_budget_ms setting)
    calibration: Calibration | None = None
    body: BodyScale | None = None  # the create request's; None: the calibration's, or estimated
    estimate_body: bool = True
    name: str = ""
    hold_ms: int = 100
    lost_ms: int = 500
    tick_ms: int = 20
    hub_queue: int = 8
    resume_frames: int = 300


@dataclass
class RecordingInfo:
    name: str
    path: Path
    recorder: Recorder
    started_ns: int = field(default_factory=time.monotonic_ns)

    def describe(self) -> RecordingStatus:
        st = self.recorder.status
        return RecordingStatus(
            name=self.name,
            state=st.state.value,
            messages=st.messages,
            error=st.error,
            bytes=self.path.stat().st_size if self.path.exists() else 0,
        )


class _RecorderSlot:
    """What the pump writes to: forwards to the session's current recorder, if any."""

    def __init__(self) -> None:
        self.current: Recorder | None = None

    def write_sample(self, s: TrackerSample) -> None:
        if self.current is not None:
            self.current.write_sample(s)

    def write_tick(self, t_now_ns: int) -> None:
        if self.current is not None:
            self.current.write_tick(t_now_ns)

    def write_frame(self, f: AssembledFrame) -> None:
        if self.current is not None:
            self.current.write_frame(f)


class Session:
    def __init__(
        self,
        config: SessionConfig,
        source: TrackerSource,
        worker: ModelWorker,
        *,
        recordings_dir: Path,
        session_id: str | None = None,
    ) -> None:
        self.id = session_id or uuid.uuid4().hex[:12]
        self.config = config
        self.source = source
        self.worker = worker
        self.recordings_dir = recordings_dir
        self.created_ns = time.monotonic_ns()
        self.state = SessionState.STARTING
        self.reason: str | None = None
        cfg = config.model.model.cfg
        self.sampling = config.sampling or config.model.model.sampling
        self.assembler = FrameAssembler(
            AssemblerConfig(
                fps=round(cfg.fps),
                max_wait_ns=config.hold_ms * 1_000_000,
                max_interp_gap_ns=config.hold_ms * 1_000_000,
                lost_after_ns=config.lost_ms * 1_000_000,
            )
        )
        # Frames leave the model in bursts: `stride` frames (raised under load), or up to the
        # worker's backlog cap when it catches up. A queue shorter than a burst would drop frames
        # even for a client that keeps up, so it holds at least one largest burst plus a stride.
        stride = max(self.sampling.stride, worker.policy.max_stride)
        queue = max(config.hub_queue, min(worker.max_backlog, cfg.window - 1) + stride)
        self.hub = Hub(queue=queue, resume_frames=config.resume_frames)
        self.calibration = config.calibration
        self._estimated: BodyScale | None = None  # kept across stream restarts once frozen
        self.recent: deque[TrackerSample] = deque()
        self.app_clock = ClockOffsetEstimator() if isinstance(source, IngestSource) else None
        self.recording: RecordingInfo | None = None
        self.recordings: dict[str, RecordingInfo] = {}
        self._slot = _RecorderSlot()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task[None] | None = None
        self.job = ModelJob(
            make_sampler=self._make_sampler,
            deliver=self._deliver_threadsafe,
            on_error=self._error_threadsafe,
            on_model=self._model_threadsafe,
            base_flags=int(FrameFlag.UNTRAINED) if config.model.untrained else 0,
            budget_ms=config.latency_budget_ms,
        )
        self._announced = self.job.sampler.body  # the size the hello / body events tell
        self.frames_assembled = 0
        self.frames_invalid = 0
        self._model_down: str | None = None  # why the model backend cannot run windows now
        self.outputs: list[OscOutput] = []
        # Called on the loop with each model window's frames as they are published (metrics).
        self.on_published: Callable[[str, list[PublishedFrame]], None] | None = None

    def _make_sampler(self) -> SessionSampler:
        c = self.config
        return SessionSampler(
            c.model.model,
            c.scene,  # the feet stand on it; only a model that reads it gets crops
            self.sampling,
            seed=c.seed,
            body=self._body_source(),
        )

    def _body_source(self) -> BodyScale | StatureEstimator:
        """The user's size, in order: the create body, the calibration's height, the online
        estimate (once frozen, kept when the stream restarts), else the model's body."""
        if self.config.body is not None:
            return self.config.body
        cal = self.calibration
        if cal is not None and cal.pose != "identity":  # identity: a mocap recording's, no size
            return BodyScale(cal.user_height_m / rest_stature(), "calibration")
        if self._estimated is not None:
            return self._estimated
        if self.config.estimate_body:
            return StatureEstimator(self.config.model.fps)
        return BodyScale()

    @property
    def body(self) -> BodyScale:
        """The size the model now draws the body at."""
        return self.job.sampler.body

    @property
    def announced_body(self) -> BodyScale:
        """The size of the frames published last (what a new subscriber's hello says)."""
        return self._announced

    def rest_positions_at(self, scale: float) -> np.ndarray:
        """(22, 3) rest joints of the model's body × `scale`."""
        return self.config.model.rest_positions() * scale

    # --- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self.worker.add(self.job)
        self._task = asyncio.create_task(self._run(), name=f"session-{self.id}")

    async def _run(self) -> None:
        session_context.set(self.id)  # log records from this task (and its threads) name us
        try:
            await self._open_with_retry()
            source = self.source
            # A recorded-clock replay brings its own assembler ticks; live sources get ticks.
            replay_recorded = isinstance(source, ReplaySource) and source.clock == "recorded"
            inputs: AsyncIterator[TrackerSample | Tick] = (
                source.inputs() if isinstance(source, ReplaySource) and replay_recorded
                else self._samples()
            )  # fmt: skip
            await pump(
                self._calibrated(inputs),
                self.assembler,
                self._on_frame,
                recorder=self._slot,
                tick_s=None if replay_recorded else self.config.tick_ms / 1000,
            )
            self.worker.flush(self.job)
            self._set_state(SessionState.ENDED, "the source has no more samples")
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # the session fails alone; the service and others go on
            log.exception("session %s failed", self.id, extra={"session_id": self.id})
            self._set_state(SessionState.FAILED, f"{type(exc).__name__}: {exc}")

    async def _open_with_retry(self) -> None:
        delay = 0.1
        while True:
            try:
                await self.source.open()
                return
            except OSError as exc:
                self._set_state(SessionState.DEGRADED, f"cannot open source: {exc}")
                await asyncio.sleep(delay)
                delay = min(delay * 2, 5.0)

    async def _samples(self) -> AsyncIterator[TrackerSample | Tick]:
        async for s in self.source:
            yield s

    async def _calibrated(
        self, inputs: AsyncIterator[TrackerSample | Tick]
    ) -> AsyncIterator[TrackerSample | Tick]:
        async for item in inputs:
            if isinstance(item, TrackerSample):
                self._remember(item)
                if self.calibration is not None:
                    item = self.calibration.apply(item)
            yield item

    def _remember(self, s: TrackerSample) -> None:
        self.recent.append(s)
        horizon = s.t_host_ns - int(RECENT_SAMPLES_S * 1e9)
        while self.recent and self.recent[0].t_host_ns < horizon:
            self.recent.popleft()
        if self.app_clock is not None and s.t_device_us is not None:
            self.app_clock.update(s.t_device_us, s.t_host_ns)

    async def close(self, reason: str = "session closed") -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        self.worker.remove(self.job)
        with contextlib.suppress(Exception):
            await self.source.close()
        self.stop_recording()
        self.set_outputs([])
        self._set_state(SessionState.CLOSED, reason)
        self.hub.close()

    # --- frames ---------------------------------------------------------------------------------

    def _on_frame(self, frame: AssembledFrame) -> None:
        self.frames_assembled += 1
        self.frames_invalid += 0 if frame.valid else 1
        if not self.source.status.connected:
            # Nothing is published while the source is gone (not even held frames): the stream
            # restarts fresh once it is back.
            self._set_state(
                SessionState.DEGRADED, self.source.status.last_error or "source disconnected"
            )
            return
        if not frame.valid:
            if self.state is not SessionState.TRACKING_LOST:
                self._set_state(SessionState.TRACKING_LOST, "a tracker is silent past the timeout")
            return
        if self._model_down is not None:
            # Windows keep being tried: the first the backend serves brings the session back
            # (the worker restarted its stream when the model went away).
            self.worker.submit(self.job, frame, self._app_time(frame.t_capture_ns))
            return
        if self.state in (SessionState.TRACKING_LOST, SessionState.DEGRADED):
            self.worker.reset(self.job)  # restart the stream: nothing from before the gap
        if self.state is not SessionState.LIVE:
            self._set_state(SessionState.LIVE, None)
        self.worker.submit(self.job, frame, self._app_time(frame.t_capture_ns))

    def _app_time(self, t_capture_ns: int) -> int | None:
        clock = self.app_clock
        if clock is None or not clock.ready or t_capture_ns == 0:
            return None
        t_app = t_capture_ns - clock.offset_ns
        # The pose stream carries it as int64 ns (docs/protocol.md "Ingest", the t_us rule).
        return t_app if -(2**63) <= t_app < 2**63 else None

    def _deliver_threadsafe(self, frames: list[PublishedFrame]) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._deliver, frames)

    def _deliver(self, frames: list[PublishedFrame]) -> None:
        self._announce_body(frames)
        if self.on_published is not None:
            self.on_published(self.id, frames)
        for f in frames:
            self.hub.publish(f)
            rec = self._slot.current
            if rec is not None:
                rec.write_pose(_pose_record(f))
        for out in self.outputs:
            out.send(frames)

    def _announce_body(self, frames: list[PublishedFrame]) -> None:
        """Tell subscribers when the skeleton's size changes (the online estimate froze, a
        calibration arrived), from the first frame drawn at the new size."""
        body = self.body
        if body.source == "estimated":
            self._estimated = body
        if not frames or frames[0].body_scale == self._announced.value:
            return
        scale = frames[0].body_scale
        source = body.source if body.value == scale else self._announced.source
        self._announced = BodyScale(scale, source)
        rest = np.round(self.rest_positions_at(scale), 6).tolist()
        event = {"type": "body", "from_seq": frames[0].seq, **self._announced.to_json()}
        self.hub.broadcast({**event, "rest_positions": rest})

    def _model_threadsafe(self, reason: str | None) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._on_model, reason)

    def _on_model(self, reason: str | None) -> None:
        """The model backend went away (degraded, with its reason) or came back (live)."""
        self._model_down = reason
        backend_was_down = (self.reason or "").startswith("model backend:")
        if reason is not None:
            self._set_state(SessionState.DEGRADED, f"model backend: {reason}")
        elif self.state is SessionState.DEGRADED and backend_was_down:
            self._set_state(SessionState.LIVE, None)

    def _error_threadsafe(self, reason: str) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._set_state, SessionState.FAILED, reason)

    def _set_state(self, state: SessionState, reason: str | None) -> None:
        if state == self.state and reason == self.reason:
            return
        final = self.state in (SessionState.CLOSED, SessionState.FAILED)
        if final and state is not SessionState.CLOSED:  # only a close follows a failure
            return
        self.state, self.reason = state, reason
        log.info(
            "session %s: %s%s",
            self.id,
            state,
            f" ({reason})" if reason else "",
            extra={"session_id": self.id, "state": state},
        )
        self.hub.broadcast({"type": "status", "state": state, "reason": reason})

    # --- calibration ----------------------------------------------------------------------------

    def calibrate_from_capture(self, *, window_s: float, **kwargs: Any) -> Calibration:
        if not self.recent:
            raise ValueError("no tracker samples yet: cannot calibrate")
        end = self.recent[-1].t_host_ns
        capture = [s for s in self.recent if s.t_host_ns >= end - int(window_s * 1e9)]
        cal = calibrate(capture, **kwargs)
        self.set_calibration(cal)
        return cal

    def set_calibration(self, cal: Calibration) -> None:
        self.calibration = cal
        if self.recording is not None:
            self.recording.recorder.write_metadata("calibration", {"calibration": cal.dumps()})
        self.worker.reset(self.job)  # the body moved in the scene: do not blend across it

    # --- recording ------------------------------------------------------------------------------

    def start_recording(self, name: str) -> RecordingInfo:
        """Record to `name` in the recordings folder (the manager makes names unique; the
        recorder creates the file exclusively, FileExistsError if it is there)."""
        if self.recording is not None and self.recording.recorder.ok:
            raise ValueError(f"session {self.id} is already recording {self.recording.name!r}")
        self.recordings_dir.mkdir(parents=True, exist_ok=True)
        path = self.recordings_dir / name
        meta = sc.SessionMeta(
            software_version=__version__,
            source_url=self.config.source_url,
            config={
                "model": self.config.model.describe().model_dump(),
                "scene": self.config.scene_id,
            },
            calibration=self.calibration.to_json() if self.calibration else None,
            scene_hash=self.config.scene_hash,
            checkpoint_hash=self.config.model.sha256,
        )
        info = RecordingInfo(name, path, Recorder(path, meta))
        self.recordings[name] = info
        self.recording = info
        self._slot.current = info.recorder
        return info

    def stop_recording(self) -> RecordingInfo | None:
        info = self.recording
        if info is None:
            return None
        self._slot.current = None
        self.recording = None
        info.recorder.close()
        return info

    def recording_check(self) -> None:
        """A failed recorder (full disk) stops recording; the session goes on."""
        info = self.recording
        if info is not None and info.recorder.status.state is RecorderState.FAILED:
            self._slot.current = None
            self.recording = None
            self.hub.broadcast(
                {"type": "status", "state": self.state, "recording": info.describe().model_dump()}
            )

    # --- outputs --------------------------------------------------------------------------------

    def set_outputs(self, outputs: list[OscOutput]) -> None:
        """Replace the OSC outputs (on the loop, so no frame sees half of each list)."""
        for out in self.outputs:
            out.close()
        for out in outputs:
            out.session_id = self.id
        self.outputs = outputs

    # --- view -----------------------------------------------------------------------------------

    def describe(self) -> SessionStatus:
        self.recording_check()
        cal = self.calibration
        return SessionStatus(
            id=self.id,
            name=self.config.name,
            state=self.state,
            reason=self.reason,
            source=SourceStatus.model_validate(
                {
                    "url": self.config.source_url,
                    **self.source.status.as_dict(),
                    **ingest_status(self.source),
                }
            ),
            scene=self.config.scene_id,
            model=self.config.model.describe(),
            untrained=self.config.model.untrained,
            sampler=self._sampler_status(),
            frames=self._frame_counters(),
            subscribers=self.hub.subscribers,
            subscriber_stats=[SubscriberStats(**d) for d in self.hub.describe_subscribers()],
            finished_subscribers=[SubscriberStats(**d) for d in self.hub.finished],
            calibration=CalibrationInfo.model_validate(cal.to_json()) if cal else None,
            body=BodyInfo.model_validate(self.body.to_json()),
            recording=self.recording.describe() if self.recording else None,
            outputs=[out.describe() for out in self.outputs],
        )

    def _sampler_status(self) -> SamplerStatus:
        st = self.job.stats
        return SamplerStatus(
            steps=self.sampling.steps,
            stride=self.job.base_stride,
            stride_effective=self.job.stride,
            max_adaptive_stride=self.worker.max_stride_for(self.job),
            latency_budget_ms=self.worker.budget_ms(self.job),
            stride_raises=st.stride_raises,
            stride_falls=st.stride_falls,
            guidance=self.sampling.guided,
        )

    def _frame_counters(self) -> FrameCounters:
        st = self.job.stats
        a = self.assembler.stats
        return FrameCounters(
            assembled=self.frames_assembled,
            invalid=self.frames_invalid,
            published=self.hub.published,
            last_seq=self.hub.last_seq,
            model_windows=st.windows,
            batched_windows=st.batched_windows,
            dropped_backlog=st.dropped_backlog,
            dropped_model=st.dropped_model,
            dropped_subscribers=self.hub.dropped,
            resets=st.resets,
            assembler_dropped=a.duplicate + a.out_of_order + a.non_finite,
            assembler_skipped=a.skipped_frames,
            held={role.name.lower(): n for role, n in a.held.items()},
            lost={role.name.lower(): n for role, n in a.lost.items()},
            clock_reanchors=a.clock_reanchors,
            window_fill=round(self.job.window_fill, 3),
        )


def recording_file_name(session: Session, name: str | None) -> str:
    """The file name of a recording: `name` (".mcap" added), or one made from the session."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = name or f"{session.id}-{stamp}-{len(session.recordings)}"
    return name if name.endswith(".mcap") else name + ".mcap"


def _pose_record(f: PublishedFrame) -> sc.PoseRecord:
    return sc.PoseRecord(
        seq=f.seq,
        t_capture_ns=f.t_capture_ns,
        t_publish_ns=time.monotonic_ns(),
        root_translation=f.root_translation,
        rotations=f.rotations("quat"),
        joints=f.joints,
        flags=int(f.flags),
    )
