"""`/xr`: the headset page (WebXR) and its script, served without a token.

The page holds no data. It reads its tokens from the URL fragment, which a browser never sends to
the server, and presents them itself: as a Bearer header on REST calls and as `?token=` on its
WebSockets. Asking for a token here would put it in the page URL's query, and so in access logs.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse

router = APIRouter(tags=["xr"])
ASSETS = Path(__file__).resolve().parents[1] / "dashboard"


@router.get("/xr", response_class=HTMLResponse, response_model=None)
async def xr_page() -> FileResponse:
    return FileResponse(ASSETS / "xr.html", media_type="text/html")


@router.get("/xr/static/xr.js", response_class=FileResponse, response_model=None)
async def xr_script() -> FileResponse:
    return FileResponse(ASSETS / "static" / "xr.js", media_type="text/javascript")
