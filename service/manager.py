"""`SessionManager`: creates, finds and closes sessions, and owns what they share (the model
store, the scene store and the one model worker)."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from drivers.calibration import Calibration, rest_stature
from drivers.registry import open_source, schemes
from model.body_scale import BodyScale
from model.config import SamplerConfig, with_values
from model.sampler import StreamingSampler, WindowModel
from service import sources as _sources  # noqa: F401  (registers replay+hid:)
from service.backend import make_backend
from service.backend.ray_serve import RayOptions
from service.core.config import Settings
from service.heap import freeze_long_lived
from service.models import LoadedModel, ModelStore, shipped_checkpoint
from service.outputs import OscOutput, open_outputs
from service.paths import confine, source_file
from service.scenes import SceneEntry, SceneStore, flat_floor, is_file_ref
from service.schemas import OutputSpec, SamplerOptions, SessionCreate, SessionState
from service.session import RecordingInfo, Session, SessionConfig, recording_file_name
from service.wire import PublishedFrame
from service.worker import ModelWorker, StridePolicy

log = logging.getLogger(__name__)


# States in which a session holds no resources but its description (it stays listed until
# deleted, but no longer takes a `max_sessions` slot or pins its scene).
FINISHED = frozenset({SessionState.ENDED, SessionState.FAILED, SessionState.CLOSED})


def ray_options(settings: Settings) -> RayOptions:
    """The `ray_*` settings (plain values: building them imports no Ray)."""
    names = [f.name for f in dataclasses.fields(RayOptions)]
    return RayOptions(**{name: getattr(settings, f"ray_{name}") for name in names})


class NotFound(LookupError):
    pass


class Overloaded(RuntimeError):
    """The model cannot hold another session within the latency budgets (503 with the reason)."""


class Conflict(ValueError):
    """The request clashes with what exists (409): a taken recording name, a recording still
    being written, a scene in use or built in."""


class SessionManager:
    def __init__(self, settings: Settings, *, source_inject: dict[str, Any] | None = None) -> None:
        self.settings = settings
        default = settings.checkpoint or shipped_checkpoint(settings.checkpoint_dir)
        self.models = ModelStore(
            default=default,
            untrained=settings.untrained,
            config=settings.untrained_config,
            seed=settings.seed,
        )
        self.scenes = SceneStore(
            settings.scenes_dir,
            n_points=settings.scene_points,
            max_array_bytes=settings.max_scene_array_bytes,
        )
        # With Ray, each worker thread keeps one call in flight: at least one per replica.
        workers = settings.model_workers
        if settings.model_backend == "ray":
            workers = max(workers, settings.ray_replicas)
        self.worker = ModelWorker(
            make_backend(
                settings.model_backend,
                runtime=settings.model_runtime,
                threads=settings.model_threads or 1,
                cache_dir=settings.model_cache_dir,
                workers=settings.model_workers,
                ray=ray_options(settings),
            ),
            max_backlog=settings.max_model_backlog,
            max_batch=settings.max_batch,
            workers=workers,
            threads=settings.model_threads,
            policy=StridePolicy(
                budget_ms=settings.latency_budget_ms, max_stride=settings.max_adaptive_stride
            ),
        )
        self.sessions: dict[str, Session] = {}
        self.source_inject = dict(source_inject or {})
        self.started = False
        # Set by the app (metrics): handed to every session as its `on_published` hook.
        self.on_published: Callable[[str, list[PublishedFrame]], None] | None = None

    async def start(self) -> None:
        """Load the default model and the built-in scenes (off the loop), start the worker."""
        # Device sources block in reads on `asyncio.to_thread`; the default pool (cores + 4
        # threads) would starve sessions beyond it, so size it for every session's reader.
        workers = 8 + 2 * self.settings.max_sessions
        asyncio.get_running_loop().set_default_executor(
            ThreadPoolExecutor(max_workers=workers, thread_name_prefix="s2-io")
        )
        default = await asyncio.to_thread(self.models.default)
        await asyncio.to_thread(self.scenes.builtin)
        await asyncio.to_thread(self._warm_up, default)
        freeze_long_lived()
        self.worker.start()
        self.started = True

    def _warm_up(self, model: LoadedModel) -> None:
        """Build the backend's runtime and measure a window's cost before the first session
        (admission needs it; the first window would pay for it)."""
        scene = flat_floor() if model.model.uses_scene else None
        st = self.settings
        first = (
            f"; the first start with these weights exports their graphs into "
            f"{st.model_cache_dir} (about 30 s on two cores)"
            if st.model_runtime == "onnx"
            else ""
        )
        log.info("warming up the model (%s backend, %s runtime%s)",
                 st.model_backend, st.model_runtime, first)  # fmt: skip
        sampling = dataclasses.replace(service_sampling(model.model.sampling, st), stride=1)
        self.worker.warm_up(lambda: StreamingSampler(model.model, scene, sampling))

    async def stop(self) -> None:
        for session in list(self.sessions.values()):
            await session.close("server shutting down")
        self.sessions.clear()
        self.worker.stop()

    def get(self, session_id: str) -> Session:
        s = self.sessions.get(session_id)
        if s is None:
            raise NotFound(f"no session {session_id!r}")
        return s

    def active(self) -> list[Session]:
        return [s for s in self.sessions.values() if s.state not in FINISHED]

    async def create(self, req: SessionCreate) -> Session:
        if len(self.active()) >= self.settings.max_sessions:
            raise ValueError(f"session limit reached ({self.settings.max_sessions})")
        self._confine_paths(req)
        model = await asyncio.to_thread(self.models.resolve, req.checkpoint)
        sampling = session_sampling(model.model, self.settings, req.sampler)
        scene_ref = req.scene or ("floor" if model.model.uses_scene else None)
        entry = None
        if scene_ref is not None:
            entry = await asyncio.to_thread(
                self.scenes.resolve, scene_ref, req.scene_up_axis, req.scene_unit_scale
            )
        cal = Calibration.from_json(req.calibration) if req.calibration is not None else None
        outputs = await self._open_outputs(req.outputs)
        try:
            source = open_source(req.source, **self._inject_for(req.source))
        except ValueError as exc:
            for out in outputs:
                out.close()
            raise SourceError(str(exc)) from None
        refused = await asyncio.to_thread(self.worker.admit, req.sampler.latency_budget_ms)
        if refused is not None:  # last: a request that is wrong anyway hears why first
            for out in outputs:
                out.close()
            raise Overloaded(refused)
        config = SessionConfig(
            source_url=req.source,
            model=model,
            scene=entry.scene if entry else None,
            scene_id=entry.id if entry else None,
            scene_hash=entry.sha256 if entry else "",
            sampling=sampling,
            seed=self.settings.seed if req.sampler.seed is None else req.sampler.seed,
            latency_budget_ms=req.sampler.latency_budget_ms,
            calibration=cal,
            body=_create_body(req),
            estimate_body=self.settings.body_estimate,
            name=req.name,
            hold_ms=self.settings.hold_ms,
            lost_ms=self.settings.lost_ms,
            tick_ms=self.settings.tick_ms,
            hub_queue=self.settings.subscriber_queue,
            resume_frames=self.settings.resume_frames,
        )
        session = Session(config, source, self.worker, recordings_dir=self.settings.recordings_dir)
        session.on_published = self.on_published
        session.set_outputs(outputs)
        if req.record:
            try:
                self.start_recording(session)
            except Conflict:
                session.set_outputs([])
                raise
        self.sessions[session.id] = session
        session.start()
        return session

    def _confine_paths(self, req: SessionCreate) -> None:
        """Server files named in the request must lie in `allowed_paths` (PathRefused: 403)."""
        roots = self.settings.path_roots
        replay_file = source_file(req.source)
        if replay_file:
            confine(replay_file, roots, "recording")
        if req.scene and is_file_ref(req.scene):
            confine(req.scene, roots, "scene")
        if req.checkpoint:
            confine(req.checkpoint, roots, "checkpoint")

    # --- recordings (names are unique across the service and the recordings folder) ------------

    def recording_owner(self, name: str) -> Session | None:
        for s in self.sessions.values():
            if name in s.recordings:
                return s
        return None

    def start_recording(self, session: Session, name: str | None = None) -> RecordingInfo:
        file_name = recording_file_name(session, name)
        owner = self.recording_owner(file_name)
        if owner is not None:
            raise Conflict(f"recording {file_name!r} belongs to session {owner.id}")
        if (self.settings.recordings_dir / file_name).is_file():  # a device is not a recording
            raise Conflict(f"recording {file_name!r} exists in the recordings folder")
        try:
            return session.start_recording(file_name)
        except FileExistsError:  # made on disk since the check: the recorder never truncates
            raise Conflict(f"recording {file_name!r} exists in the recordings folder") from None

    def delete_recording(self, name: str) -> None:
        """Remove a finished recording's file (and its name from the session that made it)."""
        path = self.settings.recordings_dir / name
        owner = self.recording_owner(name)
        if owner is not None and owner.recording is not None and owner.recording.name == name:
            raise Conflict(f"recording {name!r} is being written by session {owner.id}")
        if not path.is_file():
            raise NotFound(f"no recording {name!r}")
        path.unlink()
        if owner is not None:
            owner.recordings.pop(name, None)

    # --- scenes ---------------------------------------------------------------------------------

    def delete_scene(self, scene_id: str) -> SceneEntry:
        """Forget an uploaded scene (and its file); not while a running session uses it."""
        entry = self.scenes.get(scene_id)
        if entry is None:
            raise NotFound(f"no scene {scene_id!r}")
        if entry.builtin:
            raise Conflict(f"scene {scene_id!r} is built in and cannot be deleted")
        users = sorted(s.id for s in self.active() if s.config.scene_id == scene_id)
        if users:
            raise Conflict(f"scene {scene_id!r} is used by session(s) {', '.join(users)}")
        return self.scenes.remove(scene_id)

    async def set_outputs(self, session: Session, specs: list[OutputSpec]) -> list[OscOutput]:
        """Replace a session's outputs (all or none: a refused one changes nothing)."""
        outputs = await self._open_outputs(specs, session.outputs)
        session.set_outputs(outputs)
        return outputs

    async def _open_outputs(
        self, specs: list[OutputSpec], previous: Sequence[OscOutput] = ()
    ) -> list[OscOutput]:
        allowed = self.settings.output_hosts
        return await asyncio.to_thread(open_outputs, specs, allowed, previous)

    def _inject_for(self, url: str) -> dict[str, Any]:
        """Test doubles below our code (a fake hidapi module, a pyusb backend) for this scheme."""
        scheme = url.partition(":")[0].lower()
        wanted = {"hid": "hid_module", "usb": "usb_backend"}.get(scheme)
        return {wanted: self.source_inject[wanted]} if wanted in self.source_inject else {}

    async def delete(self, session_id: str) -> None:
        session = self.get(session_id)
        del self.sessions[session_id]
        await session.close("deleted")


class SourceError(ValueError):
    """A source URL that cannot be opened as given (400 with the accepted schemes)."""

    @property
    def accepted(self) -> list[str]:
        return [f"{name}:" for name in schemes()]


def _create_body(req: SessionCreate) -> BodyScale | None:
    """The size a create request gives (a height is over the model's body stature)."""
    b = req.body
    if b is None:
        return None
    value = b.scale if b.scale is not None else float(b.height_m or 0.0) / rest_stature()
    return BodyScale(value, "create")


def service_sampling(checkpoint: SamplerConfig, settings: Settings) -> SamplerConfig:
    """The checkpoint's sampling with the service's `sampler` settings over it."""
    return with_values(checkpoint, settings.sampler)


def session_sampling(model: WindowModel, settings: Settings, opts: SamplerOptions) -> SamplerConfig:
    """A session's sampling: the service's, with the request's stride, steps and guidance
    switch over it (guidance on is the checkpoint's own guidance)."""
    own = model.sampling
    base = service_sampling(own, settings)
    if opts.guidance is not None:
        on = opts.guidance
        base = dataclasses.replace(base, guidance=own.guidance) if on else base.unguided()
    stride = base.stride if opts.stride is None else opts.stride
    if not 1 <= stride < model.cfg.window:
        raise ValueError(f"sampler.stride must be in [1, {model.cfg.window - 1}], got {stride}")
    steps = base.steps if opts.steps is None else opts.steps
    if steps > base.t_start:
        raise ValueError(f"sampler.steps must be ≤ {base.t_start}, got {steps}")
    return dataclasses.replace(base, stride=stride, steps=steps)
