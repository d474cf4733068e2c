"""The service's long-lived heap (modules, torch, the model) is out of the cyclic collector's
way once it has started: a full collection walking it stalled the event loop for hundreds of
milliseconds, long enough for every session's trackers to look lost at once."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

STARTED = textwrap.dedent(
    """
    import asyncio, gc, json, tempfile
    from service.core.config import Settings
    from service.manager import SessionManager

    async def main():
        settings = Settings(
            model_backend="inprocess", model_runtime="torch", data_dir=tempfile.mkdtemp()
        )
        manager = SessionManager(settings)
        await manager.start()
        print(json.dumps({"frozen": gc.get_freeze_count(), "tracked": len(gc.get_objects())}))
        await manager.stop()

    asyncio.run(main())
    """
)


def test_a_started_service_leaves_its_long_lived_objects_out_of_collections() -> None:
    out = subprocess.run(
        [sys.executable, "-c", STARTED], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    # What a full collection still walks is a small part of what is alive.
    assert counts["frozen"] > 10 * counts["tracked"], counts
