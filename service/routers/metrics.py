"""`/metrics` (Prometheus text, admin) and `/v1/stats` (the dashboard's rolling view, subscribe)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import AdminAuth, ManagerDep, SubscribeAuth
from service.metrics import Metrics, session_stats
from service.responses import StatsView

router = APIRouter(tags=["ops"])


def _metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


@router.get(
    "/metrics", dependencies=[AdminAuth], response_class=PlainTextResponse, response_model=None
)
async def metrics(request: Request) -> Response:
    return Response(generate_latest(_metrics(request).registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/stats", dependencies=[SubscribeAuth], response_model=StatsView)
async def stats(request: Request, manager: ManagerDep) -> StatsView:
    return session_stats(_metrics(request), manager)
