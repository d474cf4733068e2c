"""`/healthz` (alive), `/readyz` (model loaded, sources connected), `/v1/status`."""

from __future__ import annotations

import os
import time
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service import __version__
from service.deps import ManagerDep, SubscribeAuth

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz")
async def readyz(manager: ManagerDep) -> JSONResponse:
    disconnected = [s.id for s in manager.sessions.values() if not s.source.status.connected]
    ready = manager.started and not disconnected
    body = {"ready": ready, "model_loaded": manager.started, "disconnected_sessions": disconnected}
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get("/v1/status", dependencies=[SubscribeAuth])
async def status(manager: ManagerDep) -> dict[str, Any]:
    model = manager.models.default()
    w = manager.worker
    cpu = os.times()
    return {
        "version": __version__,
        "model": model.describe(),
        "untrained": model.untrained,
        "sessions": len(manager.sessions),
        "worker": {"forward_passes": w.batches, "windows": w.windows, "busy_s": round(w.busy_s, 3)},
        "process_cpu_s": round(cpu.user + cpu.system, 3),
        "monotonic_ns": time.monotonic_ns(),
    }


@router.get("/dashboard")
async def dashboard() -> JSONResponse:
    return JSONResponse(
        {"error": "the dashboard is not built yet (a later issue); use /v1/status"},
        status_code=501,
    )
