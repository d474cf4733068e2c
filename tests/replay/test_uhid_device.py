"""`s2stream replay --as hid` through a real kernel HID device (uhid) where one can be made, and
its fallback to the in-process fake hidapi device where not (this machine, most CI runners)."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from drivers.hid import HidSource
from replay.uhid_device import UhidSink, uhid_unavailable_reason
from service.cli import main
from tests.drivers.harness import pose, take

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "assets" / "demo.mcap"


def test_reason_names_a_missing_uhid_node(tmp_path: Path) -> None:
    reason = uhid_unavailable_reason(tmp_path / "no-uhid")
    assert reason is not None and "does not exist" in reason


def test_replay_as_hid_falls_back_and_says_why(capsys: pytest.CaptureFixture[str]) -> None:
    reason = uhid_unavailable_reason()
    if reason is None:
        pytest.skip("uhid is available here: the fallback path is not taken")
    assert main(["replay", str(DEMO), "--as", "hid", "--speed", "0", "--duration", "30"]) == 0
    captured = capsys.readouterr()
    assert f"uhid unavailable ({reason})" in captured.err
    summary = json.loads(captured.out)
    assert summary["sent"] == summary["source"]["samples"] > 0
    assert sum(summary["source"]["errors"].values()) == 0


def test_uhid_sink_is_read_by_the_real_hid_driver() -> None:
    reason = uhid_unavailable_reason()
    if reason is not None:
        pytest.skip(f"uhid test skipped: {reason}")
    vid, pid = 0x1209, 0x0002

    async def run(sink: UhidSink) -> list[int]:
        src = HidSource(vid, pid)
        await src.open()
        reader = asyncio.ensure_future(take(src, 3))
        for i in range(3):
            sink.send(pose(i, 1000 * (i + 1)))
        got = [s.seq or 0 for s in await reader]
        await src.close()
        return got

    with UhidSink(vid, pid) as sink:
        assert asyncio.run(run(sink)) == [0, 1, 2]
