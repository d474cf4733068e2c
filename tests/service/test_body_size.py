"""The user's size through the service: from the create body, from a calibration, or
estimated online; reported by the session, the hello and a body event."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from drivers.base import TRACKED_ROLES
from drivers.calibration import rest_stature
from model.body_scale import StatureEstimator
from service.app import create_app
from service.core.config import Settings

H = {"Authorization": "Bearer admin-token-1"}
# Standing still: head at 1.45 m, hands out to the sides (a T-pose, for the calibration too).
STAND = {0: [0.0, 1.45, 0.1], 1: [0.75, 1.3, 0.0], 2: [-0.75, 1.3, 0.0]}


def _client(tmp_path: Path, **kw: Any) -> TestClient:
    return TestClient(create_app(Settings(untrained=True, admin_token="admin-token-1",
                                          data_dir=tmp_path, **kw)))  # fmt: skip


def _push(client: TestClient, sid: str, frames: int, start: int = 0) -> None:
    session = client.app.state.manager.get(sid)  # type: ignore[attr-defined]
    for k in range(start, start + frames):
        for role in TRACKED_ROLES:
            session.source.push(role, STAND[int(role)], [0, 0, 0, 1], t_device_us=k * 33_333)
        time.sleep(0.03)  # about the device's own rate


def _wait(client: TestClient, sid: str, pred: Any, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # poll a condition, bounded
        info = client.get(f"/v1/sessions/{sid}", headers=H).json()
        if pred(info):
            return dict(info)
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}: {info['body']} {info['state']}")


def test_a_create_body_sizes_the_skeleton_and_the_hello_says_so(tmp_path: Path) -> None:
    with _client(tmp_path) as client:
        r = client.post("/v1/sessions", json={"source": "ingest:", "body": {"height_m": 1.6}},
                        headers=H)  # fmt: skip
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        s = 1.6 / rest_stature()
        info = client.get(f"/v1/sessions/{sid}", headers=H).json()
        assert info["body"] == {"scale": round(s, 4), "source": "create"}
        with client.websocket_connect(f"/v1/sessions/{sid}/pose?token=admin-token-1") as ws:
            hello = json.loads(ws.receive_text())
        plain = client.post("/v1/sessions", json={"source": "ingest:"}, headers=H).json()["id"]
        with client.websocket_connect(f"/v1/sessions/{plain}/pose?token=admin-token-1") as ws:
            base = json.loads(ws.receive_text())
        assert hello["body"]["source"] == "create"
        np.testing.assert_allclose(
            hello["skeleton"]["rest_positions"],
            s * np.array(base["skeleton"]["rest_positions"]),
            atol=2e-6,
        )


@pytest.mark.parametrize(
    "body",
    [{"height_m": 1.6, "scale": 1.0}, {}, {"height_m": 3.0}, {"scale": 0.1}, {"tall": True}],
)
def test_a_bad_create_body_is_refused_with_its_field(tmp_path: Path, body: dict) -> None:
    with _client(tmp_path) as client:
        r = client.post("/v1/sessions", json={"source": "ingest:", "body": body}, headers=H)
        assert r.status_code == 422 and "body" in r.text


def test_a_calibration_gives_the_size_and_the_estimate_is_announced(tmp_path: Path) -> None:
    with _client(tmp_path) as client:
        sid = client.post("/v1/sessions", json={"source": "ingest:"}, headers=H).json()["id"]
        with client.websocket_connect(f"/v1/sessions/{sid}/pose?token=admin-token-1") as ws:
            hello = json.loads(ws.receive_text())
            assert hello["body"] == {"scale": 1.0, "source": "estimating"}
            _push(client, sid, 50)
            events = []
            for _ in range(300):  # frames and body events, until the estimate froze (bounded)
                msg = json.loads(ws.receive_text())
                if msg.get("type") == "body":
                    events.append(msg)
                    if msg["source"] == "estimated":
                        break
        assert events and events[0]["source"] == "estimating"  # provisional first
        event = events[-1]
        expect = 1.45 / StatureEstimator().reference
        assert event["source"] == "estimated"
        assert event["scale"] == pytest.approx(expect, abs=1e-4)
        assert event["from_seq"] > 0 and len(event["rest_positions"]) == 22
        _wait(client, sid, lambda i: i["body"]["source"] == "estimated", "estimated")
        r = client.post(f"/v1/sessions/{sid}/calibration", json={"pose": "tpose"}, headers=H)
        assert r.status_code == 200, r.text
        height = r.json()["user_height_m"]
        _push(client, sid, 20, start=50)
        info = _wait(client, sid, lambda i: i["body"]["source"] == "calibration", "calibrated")
        assert info["body"]["scale"] == pytest.approx(height / rest_stature(), abs=1e-4)


def test_estimation_can_be_switched_off(tmp_path: Path) -> None:
    with _client(tmp_path, body_estimate=False) as client:
        sid = client.post("/v1/sessions", json={"source": "ingest:"}, headers=H).json()["id"]
        _push(client, sid, 50)
        info = _wait(client, sid, lambda i: i["frames"]["published"] >= 1, "frames")
        assert info["body"] == {"scale": 1.0, "source": "none"}
