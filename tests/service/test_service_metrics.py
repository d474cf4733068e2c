"""`/metrics` and `/v1/stats` with real sessions on fake HID hubs (the real HID driver runs):
counters rise, histograms fill, a lost device shows `degraded` in status and metrics while the
instance stays ready; the rolling-window maths on its own."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from prometheus_client.parser import text_string_to_metric_families

from replay.fake_hid import FakeHidApi, FakeHidDevice
from replay.player import HidSink, Player, PlayerOptions
from service.app import create_app
from service.core.config import Settings
from service.metrics import ALL_STAGES, STAGES, PublishRate, RollingLatency

ADMIN = "admin-token-1"
SUB = "subscribe-token-1"
H = {"Authorization": f"Bearer {ADMIN}"}
Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def scrape(client: TestClient) -> Samples:
    r = client.get("/metrics", headers=H)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    out: Samples = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def value(samples: Samples, name: str, **labels: str) -> float:
    """The one sample of `name` whose labels include `labels`."""
    hits = [
        v
        for (n, ls), v in samples.items()
        if n == name and all(dict(ls).get(k) == x for k, x in labels.items())
    ]
    assert len(hits) == 1, f"{name} {labels}: {len(hits)} samples"
    return hits[0]


def wait_for(pred: Callable[[], Any], what: str, timeout_s: float = 30) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:  # poll a condition, bounded
        got = pred()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_metrics_rise_and_a_lost_device_degrades_only_its_session(
    tmp_path: Path, walk_recording: Path
) -> None:
    dev = FakeHidDevice(0x1209, 0x0007, serial="A")
    api = FakeHidApi([dev])
    settings = Settings(
        untrained=True,
        checkpoint_dir=tmp_path / "no-checkpoints",  # the untrained model even if one is shipped
        admin_token=ADMIN,
        subscribe_token=SUB,
        data_dir=tmp_path,
        max_sessions=4,
    )
    player = Player(walk_recording, HidSink(dev), PlayerOptions(loop=True)).start()
    try:
        with TestClient(create_app(settings, source_inject={"hid_module": api})) as client:
            # Auth (docs/protocol.md §2): /metrics is admin-only once tokens exist.
            assert client.get("/metrics").status_code == 401
            sub_only = {"Authorization": f"Bearer {SUB}"}
            assert client.get("/metrics", headers=sub_only).status_code == 403
            assert client.get("/v1/stats", headers=sub_only).status_code == 200

            body = {"source": "hid://1209:0007?serial=A&backoff=0.05&backoff_cap=0.1", "name": "a"}
            sid = client.post("/v1/sessions", json=body, headers=H).json()["id"]
            sel = {"session": sid}
            m0 = wait_for(
                lambda: (
                    (m := scrape(client))
                    and value(m, "s2stream_frames_published_total", **sel) > 0
                    and m
                ),
                "published frames",
            )
            with client.websocket_connect(f"/v1/sessions/{sid}/pose?token={SUB}") as ws:
                assert ws.receive_json()["type"] == "hello"
                got = 0
                while got < 5:
                    got += ws.receive_json().get("type") == "frame"
                m1 = scrape(client)
                assert value(m1, "s2stream_subscribers", **sel) == 1
            # Counters rise.
            for name in ("s2stream_frames_published_total", "s2stream_tracker_samples_total"):
                assert value(m1, name, **sel) > value(m0, name, **sel)
            assert value(m1, "s2stream_model_windows_total") > 0
            # Histograms have samples: every pipeline stage, the model window, end to end.
            for stage in STAGES:
                assert value(m1, "s2stream_stage_latency_seconds_count", stage=stage) > 0
            assert value(m1, "s2stream_stage_latency_seconds_count", stage=ALL_STAGES[3]) >= 5
            assert value(m1, "s2stream_end_to_end_latency_seconds_count") >= 5
            assert value(m1, "s2stream_model_window_seconds_count") > 0
            model_s = value(m1, "s2stream_stage_latency_seconds_sum", stage=STAGES[2])
            assert model_s > 0
            assert value(m1, "s2stream_device_connected", **sel) == 1
            assert value(m1, "s2stream_session_state", state="live", **sel) == 1
            assert value(m1, "s2stream_build_info") == 1
            assert value(m1, "s2stream_model_untrained") == 1
            assert 0 < value(m1, "s2stream_window_fill_ratio", **sel) <= 1
            dropped = value(m1, "s2stream_frames_dropped_total", reason="model_backlog", **sel)
            assert dropped >= 0

            # The rolling view the dashboard reads.
            stats = client.get("/v1/stats", headers=H).json()
            row = next(r for r in stats["sessions"] if r["id"] == sid)
            assert row["state"] == "live" and row["published"] > 0 and row["fps"] > 0
            lat = stats["latency_ms"]
            assert lat["end_to_end"]["n"] >= 5
            assert 0 <= lat["end_to_end"]["p50"] <= lat["end_to_end"]["p99"]

            # Unplug: the session degrades (status and metrics), the instance stays in rotation.
            dev.unplug()
            wait_for(
                lambda: client.get(f"/v1/sessions/{sid}", headers=H).json()["state"] == "degraded",
                "degraded",
            )
            m2 = scrape(client)
            assert value(m2, "s2stream_session_state", state="degraded", **sel) == 1
            assert value(m2, "s2stream_session_state", state="live", **sel) == 0
            assert value(m2, "s2stream_device_connected", **sel) == 0
            kind = {"kind": "disconnect", **sel}
            assert value(m2, "s2stream_tracker_errors_total", **kind) >= 1
            r = client.get("/readyz")
            assert r.status_code == 200 and r.json()["ready"] is True
            assert r.json()["degraded_sessions"] == 1  # a count: /readyz needs no token
            row = next(r for r in client.get("/v1/stats", headers=H).json()["sessions"])
            assert row["state"] == "degraded" and row["connected"] is False

            dev.replug()
            wait_for(
                lambda: value(scrape(client), "s2stream_session_state", state="live", **sel) == 1,
                "live again",
            )
            assert value(scrape(client), "s2stream_source_reconnects_total", **sel) >= 1
    finally:
        player.stop()


def test_readyz_reasons_when_full(tmp_path: Path) -> None:
    settings = Settings(untrained=True, admin_token=ADMIN, data_dir=tmp_path, max_sessions=1)
    with TestClient(create_app(settings)) as client:
        assert client.get("/readyz").json()["ready"] is True
        r = client.post("/v1/sessions", json={"source": "ingest:"}, headers=H)
        assert r.status_code == 201
        r = client.get("/readyz")
        assert r.status_code == 503
        body = r.json()
        assert body["ready"] is False and body["accepting_sessions"] is False
        assert body["reasons"] == ["session limit reached (1)"]
        assert body["model_loaded"] is True and "simple_room" in body["scenes"]


def test_rolling_latency_forgets_samples_older_than_its_window() -> None:
    roll = RollingLatency(window_s=1.0)
    s = STAGES[0]
    for i in range(100):
        roll.add(s, i * 10_000_000, float(i))  # 0..0.99 s, value = index
    now = 1_500_000_000  # samples older than 0.5 s are out of the window
    got = roll.summary(now)[s]
    assert got["n"] == 50
    assert got["p50"] == float(np.percentile(np.arange(50, 100), 50))
    assert roll.summary(now)["end_to_end"] == {"p50": None, "p99": None, "n": 0}


@given(st.lists(st.floats(0, 1e4, allow_nan=False), min_size=1, max_size=200))
def test_rolling_percentiles_are_ordered_and_bounded(values: list[float]) -> None:
    roll = RollingLatency(window_s=10.0)
    for v in values:
        roll.add("end_to_end", 0, v)
    got = roll.summary(0)["end_to_end"]
    assert got["n"] == len(values)
    p50, p99 = got["p50"], got["p99"]
    assert isinstance(p50, float) and isinstance(p99, float)
    assert min(values) - 1e-3 <= p50 <= p99 <= max(values) + 1e-3


def test_publish_rate_counts_the_last_seconds_per_session() -> None:
    rate = PublishRate(window_s=2.0)
    for k in range(60):
        rate.add("a", k * 100_000_000)  # 10 Hz for 6 s
    assert rate.fps("a", now_ns=6_000_000_000) == 10.0
    assert rate.fps("b", now_ns=6_000_000_000) == 0.0
    rate.forget(["b"])
    assert rate.fps("a", now_ns=6_000_000_000) == 0.0


def test_dashboard_and_its_data_need_a_subscribe_token(tmp_path: Path) -> None:
    settings = Settings(untrained=True, admin_token=ADMIN, subscribe_token=SUB, data_dir=tmp_path)
    with TestClient(create_app(settings)) as client:
        assert client.get("/dashboard").status_code == 401
        assert client.get("/dashboard?token=wrong-token-1").status_code == 403
        page = client.get(f"/dashboard?token={SUB}")
        assert page.status_code == 200 and "<canvas" in page.text
        # The assets hold no data: a browser loads them without the token.
        assert client.get("/dashboard/static/view3d.js").status_code == 200
        assert client.get("/v1/stats").status_code == 401
        sid = client.post("/v1/sessions", json={"source": "ingest:"}, headers=H).json()["id"]
        assert client.get(f"/v1/sessions/{sid}/trackers").status_code == 401
        r = client.get(f"/v1/sessions/{sid}/scene/points?n=10&token={SUB}")
        assert r.status_code == 200 and len(r.json()["points"]) <= 10
