"""`/metrics` (Prometheus text, admin) and `/v1/stats` (the dashboard's rolling view, subscribe)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import AdminAuth, ManagerDep, SubscribeAuth
from service.metrics import Metrics, session_stats

router = APIRouter(tags=["ops"])


def _metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


@router.get("/metrics", dependencies=[AdminAuth])
async def metrics(request: Request) -> Response:
    return Response(generate_latest(_metrics(request).registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/stats", dependencies=[SubscribeAuth])
async def stats(request: Request, manager: ManagerDep) -> dict[str, Any]:
    return session_stats(_metrics(request), manager)
