"""Against the real server (uvicorn subprocess, dev mode: no tokens, loopback): `/healthz`,
`/readyz`, `/metrics` open on loopback, the bundled dashboard (no CDN), and the 3D view's
scene-points and trackers endpoints."""

from __future__ import annotations

import re
import urllib.error
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families
from service_server import Server

from service.client import ServiceError
from service.routers.dashboard import ASSETS, STATIC


def get(server: Server, path: str) -> tuple[int, str, str]:
    try:
        with urllib.request.urlopen(server.base + path, timeout=30) as r:
            return r.status, r.headers.get("content-type", ""), r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("content-type", ""), exc.read().decode()


def test_healthz_and_readyz(server: Server) -> None:
    rest = server.rest()
    assert rest.request("GET", "/healthz") == {"status": "ok"}
    ready = rest.request("GET", "/readyz")
    assert ready["ready"] is True and ready["reasons"] == []
    assert ready["model_loaded"] is True and ready["accepting_sessions"] is True
    assert {"floor", "simple_room"} <= set(ready["scenes"])


def test_metrics_is_prometheus_text_and_open_on_loopback_in_dev(server: Server) -> None:
    status, ctype, text = get(server, "/metrics")
    assert status == 200 and ctype.startswith("text/plain")
    names = {f.name for f in text_string_to_metric_families(text)}
    expected = {
        "s2stream_stage_latency_seconds",
        "s2stream_end_to_end_latency_seconds",
        "s2stream_model_window_seconds",
        "s2stream_build_info",
        "s2stream_ready",
        "s2stream_sessions",
    }
    assert expected <= names


def test_dashboard_page_and_assets_are_bundled(server: Server) -> None:
    status, ctype, html = get(server, "/dashboard")
    assert status == 200 and ctype.startswith("text/html")
    scripts = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert scripts and all(s.startswith("/dashboard/static/") or s == "data:," for s in scripts)
    for name, kind in STATIC.items():
        status, ctype, text = get(server, f"/dashboard/static/{name}")
        assert status == 200 and ctype.startswith(kind) and text
        assert "http://" not in text and "https://" not in text, f"{name} loads from outside"
    assert (ASSETS / "index.html").is_file()
    status, _, body = get(server, "/dashboard/static/index.html")  # only the listed names
    assert status == 404 and "no dashboard asset" in body
    assert get(server, "/dashboard/static/..%2F..%2Fapp.py")[0] == 404


def test_scene_points_and_trackers_of_a_session(server: Server) -> None:
    rest = server.rest()
    sid = rest.create_session({"source": "ingest:", "scene": "simple_room"})["id"]
    try:
        pts = rest.request("GET", f"/v1/sessions/{sid}/scene/points?n=500")
        assert pts["scene"] == "simple_room" and len(pts["points"]) == 500
        assert pts["total"] > 500 and all(len(p) == 3 for p in pts["points"])
        again = rest.request("GET", f"/v1/sessions/{sid}/scene/points?n=500")
        assert again["points"] == pts["points"]  # the same subsample every time
        trk = rest.request("GET", f"/v1/sessions/{sid}/trackers")
        assert trk["session"] == sid and trk["trackers"] == []  # no app has pushed poses
        with pytest.raises(ServiceError) as err:
            rest.request("GET", f"/v1/sessions/{sid}/scene/points?n=0")
        assert err.value.status == 422
    finally:
        rest.delete_session(sid)
