"""`/dashboard` (the bundled live page, no CDN; `/` redirects to it) and the two small views its
3D panel needs: `/v1/sessions/{id}/scene/points` (a subsample of the session's scene) and
`/v1/sessions/{id}/trackers` (the newest raw tracker poses, calibrated as the model sees them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse

from drivers.base import TrackerSample
from service.deps import SessionDep, SubscribeAuth
from service.manager import NotFound
from service.responses import ScenePoints, TrackerPose, TrackerView

router = APIRouter(tags=["dashboard"])
ASSETS = Path(__file__).resolve().parents[1] / "dashboard"
# Served by name only: nothing else under the package is reachable through this route.
STATIC = {
    "dashboard.js": "text/javascript",
    "gl.js": "text/javascript",
    "view3d.js": "text/javascript",
    "charts.js": "text/javascript",
    "dashboard.css": "text/css",
}


@router.get("/", include_in_schema=False, response_class=RedirectResponse, response_model=None)
async def front_page(request: Request) -> RedirectResponse:
    # The page reads its token (and session) from its own query, so the query goes along.
    query = request.url.query
    return RedirectResponse("/dashboard" + (f"?{query}" if query else ""))


@router.get(
    "/dashboard", dependencies=[SubscribeAuth], response_class=HTMLResponse, response_model=None
)
async def dashboard() -> FileResponse:
    return FileResponse(ASSETS / "index.html", media_type="text/html")


@router.get("/dashboard/static/{name}", response_class=FileResponse, response_model=None)
async def dashboard_asset(name: str) -> FileResponse:
    if name not in STATIC:
        raise NotFound(f"no dashboard asset {name!r}")
    return FileResponse(ASSETS / "static" / name, media_type=STATIC[name])


@router.get(
    "/v1/sessions/{session_id}/scene/points",
    dependencies=[SubscribeAuth],
    response_model=ScenePoints,
)
async def scene_points(session: SessionDep, n: int = Query(4000, ge=1, le=50_000)) -> ScenePoints:
    scene = session.config.scene
    if scene is None:
        return ScenePoints(scene=None, points=[], floor_height=0.0, total=0)
    pts = scene.points
    # An even stride over the stored points (already random surface samples): same answer
    # every call, so the view does not flicker on reload.
    step = max(1, len(pts) // n)
    sub = pts[::step][:n]
    return ScenePoints(
        scene=session.config.scene_id,
        points=np.round(sub.astype(np.float64), 3).tolist(),
        floor_height=float(scene.floor_height),
        total=len(pts),
    )


@router.get(
    "/v1/sessions/{session_id}/trackers", dependencies=[SubscribeAuth], response_model=TrackerView
)
async def trackers(session: SessionDep) -> TrackerView:
    latest: dict[str, TrackerSample] = {}
    for s in reversed(session.recent):
        name = s.role.wire_name
        if name not in latest:
            latest[name] = s
    cal = session.calibration
    out = []
    for name, s in sorted(latest.items()):
        c = cal.apply(s) if cal is not None else s
        out.append(
            TrackerPose(
                role=name,
                position=[round(float(v), 4) for v in c.position],
                orientation=[round(float(v), 5) for v in c.orientation],
                t_host_ns=s.t_host_ns,
            )
        )
    connected = session.source.status.connected
    return TrackerView(session=session.id, connected=connected, trackers=out)
