"""`s2stream demo`: the bundled recording through the fake HID hub, and where to connect."""

from __future__ import annotations

import asyncio
import os
import queue
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from service_server import REPO, free_port

from service.client import PoseStream

MAIN = "import sys; from service.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.slow
def test_demo_serves_a_live_session_and_prints_the_urls(tmp_path: Path) -> None:
    port = free_port()
    env = dict(os.environ, S2STREAM_DATA_DIR=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", MAIN, "demo", "--port", str(port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout or ()], daemon=True).start()
    out: list[str] = []
    try:
        while not any("stop" in x and "Ctrl+C" in x for x in out):
            out.append(lines.get(timeout=120))  # bounded wait for the banner
        text = "".join(out)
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
