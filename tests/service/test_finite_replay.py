"""A finite `replay+hid:` recording ends its source and its session (`ended`), never leaving it
`tracking_lost` once the player has sent the last sample; a looping one keeps going."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from fastapi.testclient import TestClient

from drivers.assembler import FrameAssembler
from drivers.pump import pump
from drivers.registry import open_source
from replay.reader import read_recording
from service.app import create_app
from service.core.config import Settings
from service.sources import FakeHidReplaySource

H = {"Authorization": "Bearer admin-token-1"}


def _play(url: str, *, limit_s: float) -> tuple[bool, int, int]:
    """Read the source through the pump: (ended by itself within limit_s, samples, frames)."""

    async def run() -> tuple[bool, int, int]:
        src = open_source(url)
        assert isinstance(src, FakeHidReplaySource)
        asm = FrameAssembler()
        async with src:
            task = asyncio.ensure_future(pump(src, asm, lambda f: None, tick_s=0.02))
            done, _ = await asyncio.wait({task}, timeout=limit_s)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        return bool(done), src.status.samples, asm.stats.frames

    return asyncio.run(run())


def test_the_source_ends_once_played_and_read(walk_recording: Path) -> None:
    sent = len(read_recording(walk_recording).samples)
    ended, samples, frames = _play(f"replay+hid:{walk_recording}?speed=4", limit_s=20)
    assert ended and samples == sent  # every sample the player sent was read, then it ended
    assert frames > 0
    looped, _, _ = _play(f"replay+hid:{walk_recording}?speed=4&loop=1", limit_s=3)
    assert not looped


def test_a_finished_replay_hid_session_ends(tmp_path: Path, walk_recording: Path) -> None:
    settings = Settings(
        untrained=True,
        admin_token="admin-token-1",
        data_dir=tmp_path,
        allowed_paths=[walk_recording.parent],
        model_backend="inprocess",
    )
    with TestClient(create_app(settings)) as client:
        body = {"source": f"replay+hid:{walk_recording}", "scene": "floor"}
        r = client.post("/v1/sessions", json=body, headers=H)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        seen: list[str] = []
        deadline = time.monotonic() + 30  # the recording plays for 5.6 s
        while time.monotonic() < deadline:
            info = client.get(f"/v1/sessions/{sid}", headers=H).json()
            if not seen or seen[-1] != info["state"]:
                seen.append(info["state"])
            if info["state"] in ("ended", "failed"):
                break
            time.sleep(0.05)
        assert seen[-1] == "ended", seen
        assert "tracking_lost" not in seen and "failed" not in seen, seen
        assert info["reason"] == "the source has no more samples"
        assert info["frames"]["published"] > 100
