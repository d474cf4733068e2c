"""SIGTERM: recordings are finished, WebSockets close with 1001, the process exits."""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
from service_server import start_server
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from replay.reader import read_recording
from service.client import PoseStream


@pytest.mark.slow
def test_sigterm_finishes_recordings_and_closes_sockets_with_1001(
    tmp_path: Path, walk_recording: Path
) -> None:
    srv = start_server(tmp_path, "--untrained")
    try:
        rest = srv.rest()
        body = {"source": f"replay+hid:{walk_recording}?loop=1", "record": True}
        sid = rest.create_session(body)["id"]
        ing_sid = rest.create_session({"source": "ingest:"})["id"]
        rec_name = rest.session(sid)["recording"]["name"]

        async def main() -> tuple[int | None, int | None, int]:
            async with (
                PoseStream(rest.ws_url(sid), reconnect=False) as stream,
                connect(rest.ws_url(ing_sid, "ingest")) as ingest,
            ):
                await ingest.recv()
                n = 0
                async for _ in stream:
                    n += 1
                    if n == 20:
                        srv.proc.send_signal(signal.SIGTERM)
                try:
                    while True:
                        await ingest.recv()
                except ConnectionClosed as exc:
                    ingest_code = exc.rcvd.code if exc.rcvd else None
                return stream.close_code, ingest_code, n

        pose_code, ingest_code, n = asyncio.run(main())
        assert pose_code == 1001 and ingest_code == 1001 and n >= 20
        srv.proc.wait(timeout=30)
    finally:
        srv.stop()
    rec = read_recording(srv.data_dir / "recordings" / rec_name)
    assert rec.complete and rec.error is None  # finished (summary written), not cut off
    assert len(rec.poses) >= 20 and len(rec.samples) > 0
    assert "shutting down" in srv.log.read_text() or "closed" in srv.log.read_text()


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    """A throwaway certificate for localhost (openssl CLI; the test skips without it)."""
    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=DNS:localhost"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return cert, key


@pytest.mark.slow
def test_tls_serves_https_and_wss(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make a test certificate")
    import ssl
    import urllib.request

    cert, key = _self_signed(tmp_path)
    ctx = ssl.create_default_context(cafile=str(cert))
    tls_args = ("--tls-certfile", str(cert), "--tls-keyfile", str(key))
    srv = start_server(tmp_path, "--untrained", *tls_args, tls=ctx)
    try:
        url = f"https://localhost:{srv.port}"
        with urllib.request.urlopen(f"{url}/healthz", context=ctx, timeout=30) as r:
            assert r.status == 200
        req = urllib.request.Request(
            f"{url}/v1/sessions", data=b'{"source": "ingest:"}', method="POST",
            headers={"Content-Type": "application/json"},
        )  # fmt: skip
        with urllib.request.urlopen(req, context=ctx, timeout=30) as r:
            sid = json.loads(r.read())["id"]

        async def hello() -> dict:
            wss = f"wss://localhost:{srv.port}/v1/sessions/{sid}/pose"
            async with connect(wss, ssl=ctx) as ws:
                return dict(json.loads(await ws.recv()))

        assert asyncio.run(hello())["protocol"] == "s2stream.pose"
    finally:
        srv.stop()
