"""`ModelWorker`: the scheduler that runs every live session's windows, off the event loop.

Sessions hand assembled frames to `submit` (from the loop; cheap). `workers` threads take turns
at the due sessions (a session is due when `stride` frames wait): earliest deadline first (the
oldest waiting frame's capture time plus the latency budget), up to `max_batch` sessions sharing a
batch key in one backend call. Each session's window state (its `StreamingSampler`) stays here;
the backend (`service.backend`) only turns the window requests into the frames to publish, which
go back to each session's `deliver` callback.

Bounded latency under overload: every session has a latency budget (t_capture → publish). When a
window's oldest frame took longer, the session's stride rises by one (its windows publish more
frames each, so the model runs less often), up to `max_adaptive_stride`; after `calm_s` within
budget it falls back by one when the measured load leaves room for it. Frames from a raised
stride carry `FrameFlag.ADAPTIVE_STRIDE`; every frame carries its window's stride. `admission`
refuses a new session when even the largest stride could not hold every session's budget.

Dropping by policy: each session's inbox holds at most `max_backlog` frames; the oldest beyond it
are dropped and counted (`dropped_backlog`). A failing window fails only its own session.
Every published frame carries t_capture, t_assembled, t_model_start (when a worker took the
session's frames: the queue stage ends there) and t_model_end (host ns).

`threads` sets torch's intra-op thread count in each worker thread when it starts (with OpenMP
the setting belongs to the calling thread). None keeps torch's default.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from drivers.assembler import AssembledFrame, RoleFlag
from model.sampler import BatchKey, PoseFrame, StreamingSampler, WindowRequest
from service.backend import BackendUnavailable, InProcessBackend, ModelBackend
from service.wire import FrameFlag, PublishedFrame

log = logging.getLogger(__name__)

EWMA = 0.1  # weight of the newest measurement in the per-window cost and load averages
ACTIVE_NS = 2_000_000_000  # a session that handed in a frame this recently counts as streaming
REMEASURE_NS = 5_000_000_000  # a refusal measures again at most this often (`admit`)


@dataclass(frozen=True)
class StridePolicy:
    """How a session's stride follows its latency (`docs/service.md`, Bounded latency)."""

    budget_ms: float = 100.0
    max_stride: int = 4
    calm_s: float = 2.0  # within budget this long before stepping down
    hold_s: float = 0.5  # after a change, wait this long before raising again
    headroom: float = 0.8  # the load (busy share of the workers) a step down may lead to


@dataclass(frozen=True)
class _Meta:
    t_capture_ns: int
    t_assembled_ns: int
    flags: int
    t_capture_app_ns: int | None


@dataclass
class JobStats:
    frames_in: int = 0
    frames_out: int = 0
    windows: int = 0
    batched_windows: int = 0  # windows that shared a backend call with another session's
    dropped_backlog: int = 0
    dropped_model: int = 0  # frames whose window no backend could run
    resets: int = 0
    model_ms_last: float = 0.0
    stride_raises: int = 0
    stride_falls: int = 0


@dataclass(eq=False)  # identity semantics: jobs live in a set
class ModelJob:
    """One session's model state: its sampler, the frames waiting for it, where results go."""

    make_sampler: Callable[[], StreamingSampler]
    deliver: Callable[[list[PublishedFrame]], None]  # called from a worker thread
    on_error: Callable[[str], None]
    # The model backend became unavailable (its reason) or is back (None); called from a worker
    # thread. The session waits meanwhile: its windows are dropped and its stream restarts.
    on_model: Callable[[str | None], None] | None = None
    base_flags: int = 0
    budget_ms: float | None = None  # None: the worker's policy
    sampler: StreamingSampler = field(init=False)
    inbox: deque[tuple[AssembledFrame, int | None]] = field(default_factory=deque)
    meta: deque[_Meta] = field(default_factory=deque)
    stats: JobStats = field(default_factory=JobStats)
    seq: int = 0
    cap: int = 1  # most frames the inbox holds (set by the worker)
    stride: int = 1  # effective: the sampler's own, or raised under load
    busy: bool = False  # a worker thread runs the window of the session now
    reset_requested: bool = False
    flush_requested: bool = False
    resumed: bool = False
    failed: str | None = None
    model_down: str | None = None  # why the backend could not run its last window
    last_frame_ns: int = 0  # when the session last handed in a frame
    changed_ns: int = 0  # when the stride last changed
    calm_since_ns: int | None = None  # since when its windows stay within budget

    def __post_init__(self) -> None:
        self.sampler = self.make_sampler()
        self.stride = self.sampler.stride

    @property
    def base_stride(self) -> int:
        return self.sampler.stride

    @property
    def window_fill(self) -> float:
        """The sampler's window fill, safe to read from any thread: plain int reads of a sampler
        that only a worker thread changes (a reset swaps in a fresh one, read whole)."""
        return self.sampler.window_fill


class ModelWorker:
    def __init__(
        self,
        backend: ModelBackend | None = None,
        *,
        max_backlog: int = 40,
        max_batch: int = 4,
        workers: int = 1,
        threads: int | None = None,
        policy: StridePolicy | None = None,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.backend: ModelBackend = backend or InProcessBackend()
        self.max_backlog = max_backlog
        self.max_batch = max_batch
        self.workers = workers
        self.threads = threads
        self.policy = policy or StridePolicy()
        if self.policy.max_stride < 1:
            raise ValueError(f"max_adaptive_stride must be >= 1, got {self.policy.max_stride}")
        self._jobs: set[ModelJob] = set()
        self._cond = threading.Condition()
        self._stop = False
        self._threads = [
            threading.Thread(target=self._loop, name=f"model-worker-{i}", daemon=True)
            for i in range(workers)
        ]
        self.batches = 0  # backend calls
        self.windows = 0  # windows (sessions × calls)
        self.busy_s = 0.0
        self.window_ms = 0.0  # EWMA of one window's model CPU time (0: none measured yet)
        self.load = 0.0  # EWMA of the busy share of the workers
        self._load_t_ns = time.monotonic_ns()
        self._load_busy_s = 0.0
        # What the warm-up measured with, to measure again (`admit`).
        self._warm_sampler: Callable[[], StreamingSampler] | None = None
        self._warm_windows = 4
        self._measured_ns = 0
        self._remeasuring = threading.Lock()

    # --- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=30)
        self.backend.close()

    def warm_up(self, make_sampler: Callable[[], StreamingSampler], windows: int = 4) -> None:
        """Run a few stride-1 windows of a standing body through the backend on this thread
        (before `start`): the runtime gets built and a window's cost measured."""
        self._warm_sampler = make_sampler
        self._warm_windows = windows
        sampler = make_sampler()
        self.backend.warm_up(sampler.model)
        self._add_scene(sampler)
        self.window_ms = self._measure(sampler, windows)
        self._measured_ns = time.monotonic_ns()
        log.info("model warm: %.1f ms per window (%s)", self.window_ms, self.backend.name)

    def _measure(self, sampler: StreamingSampler, windows: int) -> float:
        """The median model time of `windows` stride-1 windows (after one that pays for what
        is built lazily) of a standing body."""
        before = torch.get_num_threads()
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        try:
            pos = np.array([[0.0, 1.6, 0.0], [0.25, 1.0, 0.15], [-0.25, 1.0, 0.15]], np.float32)
            quat = np.tile(np.array([0.0, 0.0, 0.0, 1.0], np.float32), (3, 1))
            for _ in range(sampler.window):
                sampler.add(pos, quat)
            times_ms = []
            for _ in range(windows + 1):
                request = sampler.prepare(cut_crop=not self.backend.cuts_scene)
                assert request is not None
                t0 = time.thread_time_ns()
                result = self.backend.run(sampler.model, [request])[0]
                cpu_s = self.backend.compute_s()
                own_s = (time.thread_time_ns() - t0) / 1e9
                times_ms.append(1000.0 * (own_s if cpu_s is None else cpu_s))
                sampler.commit(request, result)
                sampler.add(pos, quat)
            return float(np.median(times_ms[1:]))
        finally:
            torch.set_num_threads(before)

    def admit(self, budget_ms: float | None = None, fps: float = 30.0) -> str | None:
        """`admission`, but a refusal that rests on the warm-up's measure alone (no window
        served since) is checked against a fresh one first: a machine busy while the service
        started must not refuse every session on the cost it measured then. Blocks while it
        measures, so call it off the event loop."""
        refused = self.admission(budget_ms, fps)
        stale = time.monotonic_ns() - self._measured_ns > REMEASURE_NS
        if refused is None or self.windows > 0 or self._warm_sampler is None or not stale:
            return refused
        with self._remeasuring:
            if self.windows == 0 and time.monotonic_ns() - self._measured_ns > REMEASURE_NS:
                was = self.window_ms
                self.window_ms = self._measure(self._warm_sampler(), self._warm_windows)
                self._measured_ns = time.monotonic_ns()
                log.info("model re-measured: %.1f ms per window (the warm-up measured %.1f)",
                         self.window_ms, was)  # fmt: skip
        return self.admission(budget_ms, fps)

    def add(self, job: ModelJob) -> ModelJob:
        # The sampler needs fewer waiting frames than its window, and at least a largest stride.
        window = job.sampler.window
        job.cap = max(self.max_stride_for(job), min(self.max_backlog, window - 1))
        self._add_scene(job.sampler)
        with self._cond:
            self._jobs.add(job)
        return job

    def _add_scene(self, sampler: StreamingSampler) -> None:
        if sampler.scene is not None and sampler.scene_hash is not None:
            self.backend.add_scene(sampler.scene_hash, sampler.scene.points)

    def remove(self, job: ModelJob) -> None:
        with self._cond:
            self._jobs.discard(job)

    def budget_ms(self, job: ModelJob) -> float:
        return job.budget_ms if job.budget_ms is not None else self.policy.budget_ms

    def max_stride_for(self, job: ModelJob) -> int:
        return max(job.base_stride, min(self.policy.max_stride, job.sampler.window - 1))

    # --- from the event loop -------------------------------------------------------------------

    def submit(self, job: ModelJob, frame: AssembledFrame, t_capture_app_ns: int | None) -> None:
        with self._cond:
            if job.failed is not None or job not in self._jobs:
                return
            job.inbox.append((frame, t_capture_app_ns))
            job.last_frame_ns = time.monotonic_ns()
            while len(job.inbox) > job.cap:
                job.inbox.popleft()
                job.stats.dropped_backlog += 1
            self._cond.notify_all()

    def reset(self, job: ModelJob) -> None:
        """Start the session's stream afresh (after tracking loss): nothing old is kept."""
        with self._cond:
            job.inbox.clear()
            job.reset_requested = True
            self._cond.notify_all()

    def flush(self, job: ModelJob) -> None:
        """Publish what is pending even if short of a stride (the source ended)."""
        with self._cond:
            job.flush_requested = True
            self._cond.notify_all()

    def admission(self, budget_ms: float | None = None, fps: float = 30.0) -> str | None:
        """Why one more session (of that budget; None: the policy's) would break the budgets, or
        None when it fits: a window must fit its budget, and at the largest stride of every
        streaming session the model time they would all need per second must fit the workers."""
        if self.window_ms <= 0.0:
            return None  # nothing measured yet
        budget = self.policy.budget_ms if budget_ms is None else budget_ms
        if self.window_ms > budget:
            return (
                f"the model cannot hold the session's latency budget: one window takes "
                f"{self.window_ms:.1f} ms, the budget is {budget:g} ms (latency_budget_ms)"
            )
        recent = time.monotonic_ns() - ACTIVE_NS
        with self._cond:  # sessions that stream now (an idle ingest session costs nothing)
            rates = [
                fps / self.max_stride_for(j)
                for j in self._jobs
                if j.failed is None and j.last_frame_ns > recent
            ]
        rates.append(fps / self.policy.max_stride)
        need = sum(rates) * self.window_ms / 1000.0 / self.workers
        if need <= self.policy.headroom:
            return None
        return (
            f"the model cannot hold another session: at the largest stride "
            f"({self.policy.max_stride}, max_adaptive_stride) {len(rates)} sessions would keep "
            f"the model busy {need:.0%} of the time on {self.workers} worker(s) "
            f"({self.window_ms:.1f} ms per window; at most {self.policy.headroom:.0%}); raise "
            f"max_adaptive_stride or add model workers or machines"
        )

    # --- worker threads ------------------------------------------------------------------------

    def _deadline(self, job: ModelJob) -> int:
        budget = self.budget_ms(job)
        oldest = job.meta[0].t_capture_ns if job.meta else None
        if oldest is None and job.inbox:
            oldest = job.inbox[0][0].t_capture_ns
        return (oldest or 0) + int(budget * 1e6)

    def _due(self, job: ModelJob) -> bool:
        if job.failed is not None or job.busy:
            return False
        waiting = len(job.inbox) + (0 if job.reset_requested else job.sampler.pending)
        return waiting >= job.stride or (job.flush_requested and waiting > 0)

    def _take(self) -> list[tuple[ModelJob, list[tuple[AssembledFrame, int | None]]]] | None:
        """The next batch (earliest deadline first, one batch key), marked busy; None: stop."""
        with self._cond:
            while True:
                if self._stop:
                    return None
                due = sorted((j for j in self._jobs if self._due(j)), key=self._deadline)
                if due:
                    break
                self._cond.wait()
            key = _key_of(due[0])
            picked = [j for j in due if _key_of(j) == key][: self.max_batch]
            work = []
            for job in picked:
                job.busy = True
                work.append((job, list(job.inbox)))
                job.inbox.clear()
            return work

    def _loop(self) -> None:
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        while (work := self._take()) is not None:
            try:
                self._run(work)
            except Exception as exc:  # never let one bad batch stop the thread for everyone
                log.exception("model worker step failed")
                for job, _ in work:
                    self._fail(job, exc)
            finally:
                with self._cond:
                    for job, _ in work:
                        job.busy = False
                    self._cond.notify_all()

    def _run(self, work: list[tuple[ModelJob, list[tuple[AssembledFrame, int | None]]]]) -> None:
        members: list[tuple[ModelJob, WindowRequest, int]] = []
        for job, frames in work:
            t_start = time.monotonic_ns()
            try:
                req = self._prepare(job, frames)
            except Exception as exc:  # a bad window fails its own session only
                self._fail(job, exc)
                continue
            if req is not None:
                members.append((job, req, t_start))
        if members:
            self._run_group(members)

    def _prepare(
        self, job: ModelJob, frames: list[tuple[AssembledFrame, int | None]]
    ) -> WindowRequest | None:
        if job.reset_requested:
            job.sampler = job.make_sampler()
            job.meta.clear()
            job.reset_requested = False
            job.resumed = True
            job.stats.resets += 1
        for f, t_app in frames:
            job.sampler.add(f.positions, f.orientations, f.t_capture_ns)
            held = bool(np.any(f.flags & RoleFlag.HELD))
            flags = job.base_flags | (FrameFlag.HELD if held else 0)
            flags |= FrameFlag.CLOCK_REANCHOR if f.clock_reanchor else 0
            job.meta.append(_Meta(f.t_capture_ns, f.t_assembled_ns, int(flags), t_app))
            job.stats.frames_in += 1
        if job.sampler.pending < job.stride and not job.flush_requested:
            return None
        job.flush_requested = False
        if job.sampler.pending == 0:
            return None
        return job.sampler.prepare(cut_crop=not self.backend.cuts_scene)

    def _run_group(self, members: list[tuple[ModelJob, WindowRequest, int]]) -> None:
        t0 = min(t for _, _, t in members)
        model = members[0][0].sampler.model
        cpu0 = time.thread_time_ns()
        try:
            results = self.backend.run(model, [r for _, r, _ in members])
        except BackendUnavailable as exc:  # nothing runs the model now: wait, do not fail
            for job, _, _ in members:
                self._model_down(job, str(exc))
            return
        except Exception:
            if len(members) == 1:
                job = members[0][0]
                self._fail(job, RuntimeError("model window failed"), log_exc=True)
                return
            for m in members:  # isolate the culprit: run each session on its own
                self._run_group([m])
            return
        t1 = time.monotonic_ns()
        cpu_s = self.backend.compute_s()
        if cpu_s is None:
            cpu_s = (time.thread_time_ns() - cpu0) / 1e9
        self._account(len(members), (t1 - t0) / 1e9, cpu_s)
        restart = FrameFlag.MODEL_RESTART if self.backend.retried() else 0
        for (job, req, t_start), result in zip(members, results, strict=True):
            if job.model_down is not None:
                job.model_down = None
                if job.on_model is not None:
                    job.on_model(None)
            job.stats.windows += 1
            job.stats.batched_windows += 1 if len(members) > 1 else 0
            job.stats.model_ms_last = (t1 - t_start) / 1e6
            poses = job.sampler.commit(req, result)
            frames = [self._frame(job, p, t_start, t1, len(poses), restart) for p in poses]
            self._adapt(job, frames, t_start)
            job.deliver(frames)

    def _account(self, windows: int, seconds: float, cpu_s: float) -> None:
        """Count a backend call: its wall time makes the load, its CPU time (this thread's, which
        other processes on the machine do not inflate) the cost of a window."""
        with self._cond:
            self.batches += 1
            self.windows += windows
            self.busy_s += seconds
            per_window = cpu_s * 1000.0 / windows
            self.window_ms = per_window if self.window_ms == 0 else (
                (1 - EWMA) * self.window_ms + EWMA * per_window
            )  # fmt: skip
            now = time.monotonic_ns()
            span = (now - self._load_t_ns) / 1e9
            if span >= 0.25:  # the busy share over the last quarter second or more
                share = (self.busy_s - self._load_busy_s) / span / self.workers
                self.load = (1 - EWMA) * self.load + EWMA * min(1.0, share)
                self._load_t_ns, self._load_busy_s = now, self.busy_s

    def _adapt(self, job: ModelJob, frames: list[PublishedFrame], t_start_ns: int) -> None:
        """Follow the session's budget with its stride (`docs/service.md`, Bounded latency).

        A window whose oldest frame missed the budget because the window waited (its newest
        frame waited over half a frame period for a worker, or more than a stride of frames
        piled up) raises the stride. A miss that a smaller stride would avoid, or a calm spell
        with room for it, lowers the stride again when the load it adds still fits.
        """
        p = self.policy
        budget = self.budget_ms(job)
        fps = float(job.sampler.model.cfg.fps)
        frame_ms = 1000.0 / fps
        t_end = frames[0].t_model_end_ns
        late_ms = (t_end - frames[0].t_capture_ns) / 1e6
        waited_ms = (t_start_ns - frames[-1].t_capture_ns) / 1e6
        backlog = len(frames) > job.stride or waited_ms > frame_ms / 2
        since_change = (t_end - job.changed_ns) / 1e9
        if late_ms > budget and backlog:
            job.calm_since_ns = None
            if job.stride < self.max_stride_for(job) and since_change >= p.hold_s:
                self._set_stride(job, job.stride + 1, t_end)
            return
        if job.stride <= job.base_stride:
            return
        if job.calm_since_ns is None:
            job.calm_since_ns = t_end
        calm = (t_end - job.calm_since_ns) / 1e9 >= p.calm_s
        if not (calm or late_ms > budget) or since_change < p.hold_s:
            return
        if late_ms - frame_ms > 0.9 * budget:
            return  # one frame less to wait for would still miss it
        lower = job.stride - 1
        extra = (fps / lower - fps / job.stride) * self.window_ms / 1000.0 / self.workers
        if self.load + extra <= p.headroom:
            self._set_stride(job, lower, t_end)

    def _set_stride(self, job: ModelJob, stride: int, t_ns: int) -> None:
        if stride > job.stride:
            job.stats.stride_raises += 1
        else:
            job.stats.stride_falls += 1
        job.stride = stride
        job.changed_ns = t_ns
        job.calm_since_ns = None

    def _frame(
        self, job: ModelJob, pose: PoseFrame, t0: int, t1: int, n: int, extra: int
    ) -> PublishedFrame:
        meta = job.meta.popleft()
        flags = meta.flags | extra
        if job.resumed:
            flags |= FrameFlag.RESUMED
            job.resumed = False
        if n > job.base_stride:
            flags |= FrameFlag.ADAPTIVE_STRIDE
        job.stats.frames_out += 1
        job.seq += 1
        return PublishedFrame(
            seq=job.seq - 1,
            local_rot=pose.local_rot.astype(np.float32),
            root_translation=pose.root_translation.astype(np.float32),
            joints=pose.joints.astype(np.float32),
            flags=flags,
            t_capture_ns=meta.t_capture_ns,
            t_assembled_ns=meta.t_assembled_ns,
            t_model_start_ns=t0,
            t_model_end_ns=t1,
            t_capture_app_ns=meta.t_capture_app_ns,
            stride=n,
            body_scale=pose.body_scale,
        )

    def _model_down(self, job: ModelJob, reason: str) -> None:
        """The window's frames are lost; the stream restarts once the model answers again."""
        job.stats.dropped_model += len(job.meta)
        with self._cond:
            job.meta.clear()
            job.reset_requested = True
        first = job.model_down is None
        job.model_down = reason
        if first and job.on_model is not None:
            job.on_model(reason)

    def _fail(self, job: ModelJob, exc: Exception, *, log_exc: bool = False) -> None:
        job.failed = f"model failed: {exc}"
        if log_exc:
            log.exception("session model failed")
        job.on_error(job.failed)


def _key_of(job: ModelJob) -> BatchKey:
    return job.sampler.batch_key
