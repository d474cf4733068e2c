"""The REST API in process (FastAPI TestClient): auth reasons, limits, sessions, scenes."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.core.config import Settings

ADMIN, SUB, ING = "admin-token-1", "subscribe-token-1", "ingest-token-1"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        untrained=True,
        checkpoint_dir=tmp_path_factory.mktemp("no-checkpoints"),  # random weights, even if shipped
        admin_token=ADMIN,
        subscribe_token=SUB,
        ingest_token=ING,
        data_dir=tmp_path_factory.mktemp("var"),
        max_upload_bytes=200_000,
        max_request_bytes=4096,
        scene_points=5000,
    )
    with TestClient(create_app(settings)) as c:
        yield c


def _h(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_auth_reasons_are_json(client: TestClient) -> None:
    r = client.get("/v1/sessions")
    assert r.status_code == 401 and "subscribe token required" in r.json()["error"]
    r = client.get("/v1/sessions", headers=_h("wrong-token-1"))
    assert r.status_code == 403 and r.json()["error"] == "token not valid for subscribe"
    assert client.get("/v1/sessions", headers=_h(SUB)).status_code == 200
    assert client.get(f"/v1/sessions?token={ADMIN}").status_code == 200  # admin works for all
    r = client.post("/v1/sessions", json={"source": "ingest:"}, headers=_h(SUB))
    assert r.status_code == 403 and "admin" in r.json()["error"]
    assert client.get("/healthz").json() == {"status": "ok"}


def test_sampler_defaults_come_from_settings_and_requests_override_them(
    client: TestClient,
) -> None:
    keys = ("steps", "stride", "guidance", "latency_budget_ms", "max_adaptive_stride")
    plain = client.post("/v1/sessions", json={"source": "ingest:"}, headers=_h(ADMIN)).json()
    assert {k: plain["sampler"][k] for k in keys} == dict(
        zip(keys, (1, 1, False, 100.0, 4), strict=True)
    )
    assert plain["sampler"]["stride_effective"] == 1
    body = {
        "source": "ingest:",
        "sampler": {"steps": 2, "stride": 10, "guidance": True, "latency_budget_ms": 250},
    }
    own = client.post("/v1/sessions", json=body, headers=_h(ADMIN)).json()
    assert {k: own["sampler"][k] for k in keys} == dict(
        zip(keys, (2, 10, True, 250.0, 10), strict=True)
    )
    for sid in (plain["id"], own["id"]):
        assert client.delete(f"/v1/sessions/{sid}", headers=_h(ADMIN)).status_code == 204


def test_session_lifecycle_and_listing(client: TestClient) -> None:
    r = client.post("/v1/sessions", json={"source": "ingest:", "name": "a"}, headers=_h(ADMIN))
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    listed = client.get("/v1/sessions", headers=_h(SUB)).json()
    assert isinstance(listed, list) and sid in [s["id"] for s in listed]
    one = client.get(f"/v1/sessions/{sid}", headers=_h(SUB)).json()
    assert one["scene"] == "floor" and one["untrained"] is True and one["model"]["untrained"]
    assert client.delete(f"/v1/sessions/{sid}", headers=_h(ADMIN)).status_code == 204
    r = client.get(f"/v1/sessions/{sid}", headers=_h(SUB))
    assert r.status_code == 404 and sid in r.json()["error"]


@pytest.mark.parametrize(
    "body, status, needle",
    [
        ({"source": "bluetooth://x"}, 400, "accepted schemes"),
        ({"source": "hid://zz:1"}, 400, "VID:PID"),
        ({"source": "ingest:", "sampler": {"stride": 500}}, 400, "sampler.stride"),
        ({"source": "ingest:", "sampler": {"steps": 0}}, 422, "sampler.steps"),
        ({"source": "ingest:", "colour": "red"}, 422, "colour"),
        ({"source": "ingest:", "calibration": {"floor_y": 0}}, 400, "calibration"),
    ],
)
def test_bad_session_requests_say_why(
    client: TestClient, body: dict[str, object], status: int, needle: str
) -> None:
    r = client.post("/v1/sessions", json=body, headers=_h(ADMIN))
    assert r.status_code == status, r.text
    assert needle in r.json()["error"]
    if "accepted schemes" in needle:
        assert {"hid:", "serial:", "usb:", "replay:", "ingest:"} <= set(r.json()["accepted"])


def test_request_body_limit(client: TestClient) -> None:
    r = client.post(
        "/v1/sessions", json={"source": "ingest:", "name": "x" * 5000}, headers=_h(ADMIN)
    )
    assert r.status_code == 413 and "exceeds" in r.json()["error"]


def _npz(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, points=points)
    return buf.getvalue()


def test_scene_upload_and_listing(client: TestClient) -> None:
    g = np.linspace(-2, 2, 40)
    x, z = np.meshgrid(g, g)
    floor = np.stack([x.ravel(), np.full(x.size, 0.1), z.ravel()], axis=1)
    r = client.post(
        "/v1/scenes?filename=room.npz&up_axis=y&unit_scale=1&name=room",
        content=_npz(floor),
        headers=_h(ADMIN),
    )
    assert r.status_code == 201, r.text
    scene = r.json()
    assert scene["points"] == len(floor) and scene["floor_height"] == pytest.approx(0.1, abs=0.03)
    ids = [s["id"] for s in client.get("/v1/scenes", headers=_h(SUB)).json()]
    assert {"floor", "simple_room", scene["id"]} <= set(ids)
    # A session uses it by id (preloaded: no file read at session creation).
    r = client.post(
        "/v1/sessions", json={"source": "ingest:", "scene": scene["id"]}, headers=_h(ADMIN)
    )
    assert r.status_code == 201 and r.json()["scene"] == scene["id"]
    client.delete(f"/v1/sessions/{r.json()['id']}", headers=_h(ADMIN))


def test_scene_units_and_up_axis(client: TestClient) -> None:
    pts = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 250.0], [50.0, 50.0, 0.0]] * 10)
    r = client.post(
        "/v1/scenes?filename=cm.npz&up_axis=z&unit_scale=0.01", content=_npz(pts), headers=_h(ADMIN)
    )
    assert r.status_code == 201, r.text
    _lo, hi = np.asarray(r.json()["bounds"])
    assert hi[1] == pytest.approx(2.5)  # file Z (250 cm) is world up, in metres


@pytest.mark.parametrize(
    "filename, data, status, needle",
    [
        ("room.fbx", b"abc", 400, "unsupported scene format"),
        ("room.glb", b"", 400, "empty"),
        ("room.glb", b"glTF\x02\x00\x00\x00garbage", 400, "room.glb"),
        ("room.npz", b"PK\x03\x04 not a zip", 400, "room.npz"),
        ("room.ply", b"x" * 300_000, 413, "limit"),
    ],
)
def test_scene_upload_errors(
    client: TestClient, filename: str, data: bytes, status: int, needle: str
) -> None:
    r = client.post(f"/v1/scenes?filename={filename}", content=data, headers=_h(ADMIN))
    assert r.status_code == status, r.text
    assert needle in r.json()["error"]


def test_scene_upload_needs_admin(client: TestClient) -> None:
    r = client.post("/v1/scenes?filename=a.npz", content=b"1", headers=_h(SUB))
    assert r.status_code == 403


def test_no_tokens_means_loopback_only(tmp_path: Path) -> None:
    # TestClient's peer is "testclient", not a loopback address: refused in dev mode.
    app = create_app(Settings(untrained=True, data_dir=tmp_path, scene_points=5000))
    with TestClient(app) as c:
        r = c.get("/v1/sessions")
        assert r.status_code == 403 and "loopback" in r.json()["error"]
