"""`s2stream demo`: the live service on built-in defaults.

Serves 127.0.0.1:8000 with one session: the bundled tracker recording (`assets/demo.mcap`, made
from a CMU walk) replayed through a fake HID tracker hub that the real HID driver reads, in the
bundled habitat room (Z-up), with the shipped checkpoint, or, while none is shipped, random
weights flagged `untrained` everywhere (announced loudly).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fastapi import FastAPI

ASSETS = Path(__file__).resolve().parents[2] / "assets"
DEMO_RECORDING = ASSETS / "demo.mcap"
UNTRAINED_NOTICE = """
********************************************************************************
*  NO TRAINED CHECKPOINT IS SHIPPED YET: the demo runs RANDOM WEIGHTS.         *
*  The stream, timings and protocol are real; the body motion is not.          *
*  Every hello, status and frame says "untrained" (frame flag bit 0).          *
********************************************************************************
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="serve the live demo (replayed trackers → pose stream)",
        description=(
            "Serve the streaming service with one demo session: assets/demo.mcap replayed through "
            "a fake HID hub (read by the real HID driver), the bundled habitat room, the shipped "
            "checkpoint (or random weights, flagged untrained, while none is shipped)."
        ),
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default %(default)s)")
    p.add_argument("--port", type=int, default=8000, help="port (default %(default)s)")
    p.add_argument("--recording", type=Path, default=DEMO_RECORDING, help="tracker recording")
    p.add_argument("--checkpoint", type=Path, default=None, help="model checkpoint (.pt)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.cli.serve import serve
    from service.core.config import load_settings
    from service.models import shipped_checkpoint

    if not args.recording.is_file():
        raise FileNotFoundError(f"{args.recording}: demo recording not found")
    settings = load_settings(None, host=args.host, port=args.port, checkpoint=args.checkpoint)
    untrained = settings.checkpoint is None and shipped_checkpoint(settings.checkpoint_dir) is None
    if untrained:
        settings = settings.model_copy(update={"untrained": True})
        print(UNTRAINED_NOTICE, file=sys.stderr)
    recording = args.recording.resolve()

    async def on_started(app: FastAPI) -> None:
        from service.schemas import SessionCreate

        body = SessionCreate(
            source=f"replay+hid:{recording}?loop=1", scene="simple_room", name="demo"
        )
        session = await app.state.manager.create(body)
        base = f"{settings.host}:{settings.port}"
        ws = f"ws://{base}/v1/sessions/{session.id}/pose"
        print("\ns2stream demo is live" + (" (UNTRAINED weights)" if untrained else ""))
        print(f"  session     {session.id}  ({session.config.source_url})")
        print(f"  pose stream {ws}?format=json&rotation=quat&positions=1")
        print(f"  dashboard   http://{base}/dashboard")
        print(f"  REST        http://{base}/v1/sessions/{session.id}")
        print(f"  try         .venv/bin/python examples/subscribe.py {ws} --frames 30")
        print("  stop        Ctrl+C\n", flush=True)

    return serve(settings, on_started=on_started)
