"""Sessions in process: a disconnected device degrades only its own session and recovers;
calibration; a full disk stops the recording, not the session; the worker batches sessions;
the window fill follows the stream."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from drivers.assembler import AssembledFrame
from drivers.base import TRACKED_ROLES
from model.sampler import StreamingSampler as SessionSampler
from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.player import HidSink, Player, PlayerOptions
from service.app import create_app
from service.core.config import Settings
from service.models import untrained_model
from service.scenes import flat_floor
from service.wire import PublishedFrame
from service.worker import ModelJob, ModelWorker

H = {"Authorization": "Bearer admin-token-1"}


def _wait(client: TestClient, sid: str, pred: Any, what: str, timeout_s: float = 30) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:  # poll a condition, bounded
        info = client.get(f"/v1/sessions/{sid}", headers=H).json()
        if pred(info):
            return dict(info)
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}: {info['state']} {info['reason']}")


@pytest.fixture
def hub() -> Iterator[tuple[FakeHidApi, FakeHidDevice, FakeHidDevice]]:
    a = FakeHidDevice(0x1209, 0x0007, serial="A")
    b = FakeHidDevice(0x1209, 0x0007, serial="B")
    yield FakeHidApi([a, b]), a, b


def test_a_disconnected_source_degrades_its_session_and_recovers(
    tmp_path: Path, walk_recording: Path, hub: tuple[FakeHidApi, FakeHidDevice, FakeHidDevice]
) -> None:
    api, dev_a, dev_b = hub
    settings = Settings(untrained=True, admin_token="admin-token-1", data_dir=tmp_path)
    players = [
        Player(walk_recording, HidSink(d), PlayerOptions(loop=True)).start() for d in (dev_a, dev_b)
    ]
    try:
        with TestClient(create_app(settings, source_inject={"hid_module": api})) as client:
            ids = []
            for serial in ("A", "B"):
                body = {"source": f"hid://1209:0007?serial={serial}&backoff=0.05&backoff_cap=0.1"}
                r = client.post("/v1/sessions", json=body, headers=H)
                assert r.status_code == 201, r.text
                ids.append(r.json()["id"])
            for sid in ids:
                _wait(client, sid, lambda i: i["frames"]["published"] > 0, "frames")
            dev_a.unplug()
            _wait(client, ids[0], lambda i: i["state"] == "degraded", "degraded")
            # The other session is untouched: still live and still publishing.
            b0 = client.get(f"/v1/sessions/{ids[1]}", headers=H).json()
            assert b0["state"] == "live"
            _wait(
                client,
                ids[1],
                lambda i: i["frames"]["published"] > b0["frames"]["published"] + 20,
                "B",
            )
            dev_a.replug()
            a = _wait(client, ids[0], lambda i: i["state"] == "live", "recovered")
            assert a["source"]["reconnects"] >= 1 and a["source"]["errors"]["disconnect"] >= 1
            n = a["frames"]["published"]
            a = _wait(client, ids[0], lambda i: i["frames"]["published"] > n + 10, "publishing")
            assert a["frames"]["resets"] >= 1  # the stream restarted, nothing blended across
            r = client.get("/readyz")
            assert r.status_code == 200 and r.json()["ready"] is True
    finally:
        for p in players:
            p.stop()


def test_calibration_from_a_capture_and_a_stored_one(tmp_path: Path) -> None:
    settings = Settings(untrained=True, admin_token="admin-token-1", data_dir=tmp_path)
    with TestClient(create_app(settings)) as client:
        sid = client.post("/v1/sessions", json={"source": "ingest:"}, headers=H).json()["id"]
        r = client.post(f"/v1/sessions/{sid}/calibration", json={}, headers=H)
        assert r.status_code == 400 and "no tracker samples" in r.json()["error"]
        session = client.app.state.manager.get(sid)  # type: ignore[attr-defined]
        # A T-pose held still: head at 1.6 m, hands out to the sides.
        pos = {0: [0.0, 1.6, 0.1], 1: [0.8, 1.45, 0.0], 2: [-0.8, 1.45, 0.0]}
        for k in range(30):
            for role in TRACKED_ROLES:
                session.source.push(role, pos[int(role)], [0, 0, 0, 1], t_device_us=k * 11_000)
        with client.websocket_connect(f"/v1/sessions/{sid}/pose?token=admin-token-1"):
            pass  # an open stream does not block calibration
        deadline = time.monotonic() + 10
        while not session.recent and time.monotonic() < deadline:
            time.sleep(0.02)
        r = client.post(f"/v1/sessions/{sid}/calibration", json={"pose": "tpose"}, headers=H)
        assert r.status_code == 200, r.text
        cal = r.json()
        assert 1.6 < cal["user_height_m"] < 1.8 and cal["pose"] == "tpose"
        got = client.get(f"/v1/sessions/{sid}/calibration", headers=H).json()
        assert got == cal
        r = client.post(
            f"/v1/sessions/{sid}/calibration", json={"calibration": {"floor_y": 1}}, headers=H
        )
        assert r.status_code == 400 and "missing key" in r.json()["error"]


def test_a_full_disk_stops_the_recording_not_the_session(
    tmp_path: Path, walk_recording: Path
) -> None:
    full = Path("/dev/full")
    if not full.exists():
        pytest.skip("/dev/full not available")
    settings = Settings(
        untrained=True,
        admin_token="admin-token-1",
        data_dir=tmp_path,
        allowed_paths=[walk_recording.parent],  # the test recording's temp folder
    )
    with TestClient(create_app(settings)) as client:
        body = {"source": f"replay+hid:{walk_recording}?loop=1"}
        sid = client.post("/v1/sessions", json=body, headers=H).json()["id"]
        rec_dir = tmp_path / "recordings"
        rec_dir.mkdir(parents=True, exist_ok=True)
        (rec_dir / "full.mcap").symlink_to(full)  # every write fails with ENOSPC
        r = client.post(f"/v1/sessions/{sid}/recording", json={"name": "full"}, headers=H)
        assert r.status_code == 201, r.text
        _wait(client, sid, lambda i: i["recording"] is None, "recording stopped")
        rec = client.get("/v1/recordings", headers=H).json()
        entry = next(e for e in rec if e["name"] == "full.mcap")
        assert entry["state"] == "failed" and "disk full" in entry["error"]
        n = client.get(f"/v1/sessions/{sid}", headers=H).json()["frames"]["published"]
        info = _wait(client, sid, lambda i: i["frames"]["published"] > n + 10, "still publishing")
        assert info["state"] == "live"


def _frame(k: int, *, nan: bool = False) -> AssembledFrame:
    pos = np.array([[0.0, 1.6, 0.0], [0.25, 1.0, 0.15], [-0.25, 1.0, 0.15]])
    pos[:, 0] += 0.01 * k
    if nan:
        pos[0, 0] = np.nan
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    return AssembledFrame(k, k, k + 1, k + 2, TRACKED_ROLES, pos, quat, np.zeros(3, np.uint8))


def test_worker_batches_due_sessions_into_one_pass_and_isolates_failures() -> None:
    model = untrained_model("tiny", seed=0)
    scene = flat_floor() if model.model.uses_scene else None
    worker = ModelWorker(max_backlog=40)
    out: dict[str, list[PublishedFrame]] = {"a": [], "b": [], "bad": []}
    errors: list[str] = []

    def job(name: str) -> ModelJob:
        return worker.add(
            ModelJob(
                make_sampler=lambda: SessionSampler(model.model, scene, seed=1),
                deliver=out[name].extend,
                on_error=errors.append,
            )
        )

    a, b, bad = job("a"), job("b"), job("bad")
    stride = a.stride
    for k in range(stride):  # all three due before the worker starts: one pass for a and b
        worker.submit(a, _frame(k), None)
        worker.submit(b, _frame(k), 1000 + k)
        worker.submit(bad, _frame(k, nan=k == 1), None)
    for k in range(100):  # far more than the backlog allows: the oldest are dropped, counted
        worker.submit(a, _frame(stride + k), None)
    worker.start()
    deadline = time.monotonic() + 60
    while (len(out["b"]) < stride or not errors) and time.monotonic() < deadline:
        time.sleep(0.01)
    worker.stop()
    assert worker.windows >= 2 and a.stats.batched_windows >= 1 and b.stats.batched_windows == 1
    assert a.stats.dropped_backlog == 100 + stride - a.cap
    assert [f.seq for f in out["b"]] == list(range(stride))
    assert [f.t_capture_app_ns for f in out["b"]] == [1000 + k for k in range(stride)]
    assert all(f.t_model_start_ns <= f.t_model_end_ns for f in out["b"])
    assert errors and "NaN" in errors[0] and bad.failed is not None and out["bad"] == []


def test_devices_route_lists_the_fake_hub_with_a_url(
    tmp_path: Path, hub: tuple[FakeHidApi, FakeHidDevice, FakeHidDevice]
) -> None:
    api, _, _ = hub
    settings = Settings(untrained=True, admin_token="admin-token-1", data_dir=tmp_path)
    with TestClient(create_app(settings, source_inject={"hid_module": api})) as client:
        assert client.get("/v1/devices").status_code == 401
        body = client.get("/v1/devices", headers=H).json()
    hid = [d for d in body["devices"] if d["kind"] == "hid"]
    assert {d["serial"] for d in hid} == {"A", "B"}
    assert all(d["url"].startswith("hid://1209:0007") and d["profile"] for d in hid)


def test_worker_max_batch_one_runs_every_window_alone() -> None:
    model = untrained_model("tiny", seed=0)
    scene = flat_floor() if model.model.uses_scene else None
    worker = ModelWorker(max_batch=1)
    out: list[PublishedFrame] = []
    jobs = [
        worker.add(
            ModelJob(
                make_sampler=lambda: SessionSampler(model.model, scene, seed=1),
                deliver=out.extend,
                on_error=lambda reason: None,
            )
        )
        for _ in range(3)
    ]
    for job in jobs:
        for k in range(job.stride):
            worker.submit(job, _frame(k), None)
    worker.start()
    deadline = time.monotonic() + 60
    while len(out) < 3 * jobs[0].stride and time.monotonic() < deadline:
        time.sleep(0.01)
    worker.stop()
    assert worker.batches == 3 and worker.windows == 3
    assert all(j.stats.batched_windows == 0 for j in jobs)
    with pytest.raises(ValueError, match="max_batch"):
        ModelWorker(max_batch=0)


def test_window_fill_grows_as_frames_arrive_and_reaches_one(
    tmp_path: Path, walk_recording: Path, hub: tuple[FakeHidApi, FakeHidDevice, FakeHidDevice]
) -> None:
    api, dev, _ = hub
    settings = Settings(untrained=True, admin_token="admin-token-1", data_dir=tmp_path)
    player = Player(walk_recording, HidSink(dev), PlayerOptions(loop=True)).start()
    seen: list[dict[str, Any]] = []
    try:
        with TestClient(create_app(settings, source_inject={"hid_module": api})) as client:
            r = client.post("/v1/sessions", json={"source": "hid://1209:0007?serial=A"}, headers=H)
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
            session = client.app.state.manager.get(sid)  # type: ignore[attr-defined]
            window = session.job.sampler.window
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:  # poll until a window's worth streamed, bounded
                frames = client.get(f"/v1/sessions/{sid}", headers=H).json()["frames"]
                seen.append(frames)
                if frames["window_fill"] == 1.0:
                    break
                time.sleep(0.05)
            rows = client.get("/v1/stats", headers=H).json()["sessions"]
            row = next(x for x in rows if x["id"] == sid)
            assert row["window_fill"] == 1.0
    finally:
        player.stop()
    fills = [f["window_fill"] for f in seen]
    assert fills[-1] == 1.0 and fills == sorted(fills), fills
    assert len({x for x in fills if 0 < x < 1}) >= 2, fills  # seen growing, not only full
    for f in seen:  # the window holds what the model took: published ≤ held ≤ assembled
        low, high = min(f["published"], window) / window, min(f["assembled"], window) / window
        assert low - 1e-3 <= f["window_fill"] <= high + 1e-3, f
