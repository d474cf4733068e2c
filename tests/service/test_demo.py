"""`s2stream demo`: the bundled recording through the fake HID hub, and where to connect."""

from __future__ import annotations

import asyncio
import re
from pathlib import Path

import pytest
from service_server import REPO, free_port, start_demo

from service.client import PoseStream


@pytest.mark.slow
def test_demo_serves_a_live_session_and_prints_the_urls(tmp_path: Path) -> None:
    port = free_port()
    proc, text = start_demo(port, tmp_path)
    try:
        assert any("stop" in x and "Ctrl+C" in x for x in text.splitlines())
        no_checkpoint = not list((REPO / "checkpoints").glob("*.pt"))
        if no_checkpoint:
            assert "RANDOM WEIGHTS" in text and "UNTRAINED" in text
        url = re.search(r"pose stream (ws://\S+)", text)
        assert url is not None and f"127.0.0.1:{port}" in url.group(1)
        assert f"http://127.0.0.1:{port}/dashboard" in text
        assert "examples/subscribe.py" in text
        assert "replay+hid:" in text and "demo.mcap" in text

        async def read() -> tuple[dict, int]:
            n = 0
            async with PoseStream(url.group(1).split("?")[0], format="binary") as s:
                async for _ in s:
                    n += 1
                    if n >= 30:
                        break
                assert s.hello is not None
                return s.hello, n

        hello, n = asyncio.run(read())
        assert n == 30 and hello["untrained"] is no_checkpoint
    finally:
        proc.terminate()
        proc.wait(timeout=30)
