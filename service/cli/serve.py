"""`s2stream serve`: run the streaming service under uvicorn."""

from __future__ import annotations

import argparse
import logging
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fastapi import FastAPI

    from service.core.config import Settings

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the streaming service (REST + WebSocket)",
        description=(
            "Run the pose streaming service. Settings come from defaults < --config file < "
            "S2STREAM_* environment variables < these flags."
        ),
    )
    add_server_options(p)
    p.add_argument("--config", type=Path, default=None, help="TOML or JSON settings file")
    p.set_defaults(func=run)


def add_server_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument("--checkpoint", type=Path, default=None, help="model checkpoint (.pt)")
    p.add_argument(
        "--untrained",
        action="store_true",
        default=None,
        help="DEVELOPMENT ONLY: random realtime weights (fixed seed) when no checkpoint exists; "
        "every frame is flagged untrained",
    )
    p.add_argument("--tls-certfile", type=Path, default=None)
    p.add_argument("--tls-keyfile", type=Path, default=None)


def run(args: argparse.Namespace) -> int:
    from service.core.config import load_settings

    settings = load_settings(
        args.config,
        host=args.host,
        port=args.port,
        checkpoint=args.checkpoint,
        untrained=args.untrained,
        tls_certfile=args.tls_certfile,
        tls_keyfile=args.tls_keyfile,
    )
    return serve(settings)


def serve(
    settings: Settings,
    *,
    source_inject: dict[str, Any] | None = None,
    on_started: Callable[[FastAPI], Awaitable[None]] | None = None,
) -> int:
    """Check the bind and the model, then run uvicorn until SIGINT/SIGTERM; `on_started(app)`
    runs once the socket listens (the demo creates its session there)."""
    import uvicorn

    from service.app import create_app, shutdown
    from service.auth import check_bind
    from service.logging import configure_logging
    from service.models import shipped_checkpoint

    check_bind(settings)
    configure_logging(settings.log_level, json_lines=settings.log_json)
    if settings.checkpoint is None and shipped_checkpoint(settings.checkpoint_dir) is None:
        if not settings.untrained:
            raise ValueError(
                f"no checkpoint: none given and none shipped in {settings.checkpoint_dir}; pass "
                "--checkpoint PATH, or --untrained for development with random weights"
            )
        log.warning("*** UNTRAINED MODEL: random weights, frames are flagged untrained ***")
    app = create_app(settings, source_inject=source_inject)

    class Server(uvicorn.Server):
        async def shutdown(self, sockets: Any = None) -> None:
            # uvicorn would close open WebSockets with 1012; ours get 1001 and recordings end.
            await shutdown(app)
            await super().shutdown(sockets)

        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            if on_started is not None and self.started:
                await on_started(app)

    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=None,  # uvicorn's records go to our root handler (JSON option, rate limit)
        ws_max_size=settings.max_message_bytes,
        ws_per_message_deflate=settings.ws_compression,
        ssl_certfile=str(settings.tls_certfile) if settings.tls_certfile else None,
        ssl_keyfile=str(settings.tls_keyfile) if settings.tls_keyfile else None,
        timeout_graceful_shutdown=5,
    )
    Server(config).run(sockets=[_listen(settings.host, settings.port, settings.send_buffer_bytes)])
    return 0


def _listen(host: str, port: int, send_buffer: int) -> socket.socket:
    """The listening socket; accepted connections inherit its send buffer size."""
    family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if send_buffer:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot bind {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock
