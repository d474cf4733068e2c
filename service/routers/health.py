"""`/healthz` (alive), `/readyz` (can take sessions), `/v1/status`.

Readiness is about the instance, not its devices: a session whose source is lost degrades only
itself (its status and `s2stream_session_state`); taking the instance out of rotation would cut
every other session's subscribers too. Not ready: still loading the model and scenes, shutting
down, at the session limit, or the model backend unreachable (each with its reason). `/readyz`
needs no token, so it gives counts only; session ids are behind the subscribe token
(`/v1/sessions`).
"""

from __future__ import annotations

import os
import time

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service import __version__
from service.deps import ManagerDep, SubscribeAuth
from service.responses import Health, Readiness, ServiceStatus, WorkerCounters
from service.schemas import SessionState

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    return Health(status="ok")


# The body is the same either way; only the status code says ready (200) or not (503).
@router.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "not ready: see reasons"}},
)
async def readyz(request: Request, manager: ManagerDep) -> JSONResponse:
    reasons = []
    if not manager.started:
        reasons.append("loading the model checkpoint and scenes")
    if request.app.state.streams.shutting_down:
        reasons.append("shutting down")
    backend = manager.worker.backend.health() if manager.started else None
    if backend is not None:
        reasons.append(f"model backend ({manager.worker.backend.name}): {backend}")
    full = len(manager.sessions) >= manager.settings.max_sessions
    if full:
        reasons.append(f"session limit reached ({manager.settings.max_sessions})")
    degraded = sum(s.state is SessionState.DEGRADED for s in manager.sessions.values())
    body = Readiness(
        ready=not reasons,
        reasons=reasons,
        model_loaded=manager.started,
        model_backend=manager.worker.backend.name,
        scenes=[e.id for e in manager.scenes.list()],
        accepting_sessions=manager.started and not full,
        sessions=len(manager.sessions),
        degraded_sessions=degraded,  # informational: they do not make the instance unready
    )
    return JSONResponse(body.model_dump(), status_code=200 if not reasons else 503)


@router.get("/v1/status", dependencies=[SubscribeAuth], response_model=ServiceStatus)
async def status(manager: ManagerDep) -> ServiceStatus:
    model = manager.models.default()
    w = manager.worker
    cpu = os.times()
    return ServiceStatus(
        version=__version__,
        model=model.describe(),
        untrained=model.untrained,
        sessions=len(manager.sessions),
        worker=WorkerCounters(
            forward_passes=w.batches, windows=w.windows, busy_s=round(w.busy_s, 3)
        ),
        process_cpu_s=round(cpu.user + cpu.system, 3),
        monotonic_ns=time.monotonic_ns(),
    )
