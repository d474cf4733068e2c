"""Service latency: a REAL server on loopback, N sessions (1, 2, 4, 8) each replaying the demo
recording at device rate (90 Hz, with pacing jitter) through a fake HID hub read by the real HID
driver, one binary subscriber per session, at the server's default sampler settings unless
--stride/--steps/--guidance say otherwise.

Per stage (from each frame's timestamps): assemble (t_capture → t_assembled), queue (→ model
start: the worker takes the session's frames), model (→ model end: features, scene, prior,
denoiser, publishing), publish (→ t_publish, the send); end to end t_capture → t_publish and →
client receive. Median and p99 in ms; frames dropped (model backlog + subscriber queues), frames
received per session per second, frames per model window; server CPU use (cores busy, from
/proc) and the worker's busy share; the load average after each level. Levels: every session
count at every stride. Prints one JSON object.

    .venv/bin/python bench/latency.py [--sessions 1,2,4,8] [--strides 1,2,5,10] [--steps K]
        [--guidance on|off] [--torch-threads T] [--seconds 12] [--warmup 4]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from service.client import PoseStream, RestClient

REPO = Path(__file__).resolve().parents[1]
RECORDING = REPO / "assets" / "demo.mcap"
MAIN = "import sys; from service.cli import main; sys.exit(main(sys.argv[1:]))"
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": float("nan"), "p99": float("nan")}
    a = np.asarray(values)
    return {"median": round(float(np.median(a)), 2), "p99": round(float(np.percentile(a, 99)), 2)}


async def _subscribe(url: str, stop_at: float, warm_until: float) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {
        k: [] for k in ("assemble", "queue", "model", "publish", "total", "delivered")
    }
    out["seqs"] = []
    async with PoseStream(url, format="binary", reconnect=False) as stream:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(stop_at - time.monotonic()):
                await _receive(stream, warm_until, out)
    return out


async def _receive(stream: PoseStream, warm_until: float, out: dict[str, list[float]]) -> None:
    async for f in stream:
        now = time.monotonic_ns()
        if time.monotonic() < warm_until:
            continue
        out["assemble"].append((f.t_assembled_ns - f.t_capture_ns) / 1e6)
        out["queue"].append((f.t_model_start_ns - f.t_assembled_ns) / 1e6)
        out["model"].append((f.t_model_end_ns - f.t_model_start_ns) / 1e6)
        out["publish"].append((f.t_publish_ns - f.t_model_end_ns) / 1e6)
        out["total"].append((f.t_publish_ns - f.t_capture_ns) / 1e6)
        out["delivered"].append((now - f.t_capture_ns) / 1e6)
        out["seqs"].append(float(f.seq))


def _run_level(
    rest: RestClient, pid: int, n: int, seconds: float, warmup: float, sampler: dict[str, Any]
) -> dict[str, Any]:
    busy0 = rest.request("GET", "/v1/status")["worker"]["busy_s"]
    ids = [
        rest.create_session(
            {
                "source": f"replay+hid:{RECORDING}?loop=1&jitter_ms=3&seed={i}",
                "scene": "simple_room",
                "sampler": sampler,
            }
        )["id"]
        for i in range(n)
    ]
    t_start = time.monotonic()
    warm_until = t_start + warmup
    stop_at = warm_until + seconds

    async def main() -> list[dict[str, list[float]]]:
        subs = [_subscribe(rest.ws_url(sid), stop_at, warm_until) for sid in ids]
        return await asyncio.gather(*subs)

    cpu: list[tuple[float, float]] = []  # (wall, server cpu seconds) at warm-up end and stop

    async def with_cpu() -> list[dict[str, list[float]]]:
        task = asyncio.ensure_future(main())
        for t in (warm_until, stop_at):
            await asyncio.sleep(max(0.0, t - time.monotonic()))
            cpu.append((time.monotonic(), _cpu_s(pid)))
        return await task

    results = asyncio.run(with_cpu())
    (w0, c0), (w1, c1) = cpu
    infos = [rest.session(sid) for sid in ids]
    status = rest.request("GET", "/v1/status")
    t_end = time.monotonic()
    for sid in ids:
        rest.delete_session(sid)
    merged = {k: [v for r in results for v in r[k]] for k in results[0] if k != "seqs"}
    received = [len(r["seqs"]) for r in results]
    gaps = sum(int(np.sum(np.diff(r["seqs"]) - 1)) for r in results if len(r["seqs"]) > 1)
    published = sum(i["frames"]["published"] for i in infos)
    windows = sum(i["frames"]["model_windows"] for i in infos)
    return {
        "sessions": n,
        "sampler": infos[0]["sampler"],
        "latency_ms": {k: _stats(v) for k, v in merged.items()},
        "frames_received_per_session_per_s": round(float(np.mean(received)) / seconds, 2),
        "frames_assembled_per_session": round(
            float(np.mean([i["frames"]["assembled"] for i in infos])), 1
        ),
        "frames_missing_in_streams": gaps,
        "dropped_model_backlog": sum(i["frames"]["dropped_backlog"] for i in infos),
        "dropped_subscriber_queues": sum(i["frames"]["dropped_subscribers"] for i in infos),
        "batched_windows": sum(i["frames"]["batched_windows"] for i in infos),
        "model_windows": sum(i["frames"]["model_windows"] for i in infos),
        "source_errors": sum(sum(i["source"]["errors"].values()) for i in infos),
        "session_states": sorted(i["state"] for i in infos),
        "stream_resets": sum(i["frames"]["resets"] for i in infos),
        "frames_invalid": sum(i["frames"]["invalid"] for i in infos),
        "frames_per_model_window": round(published / max(windows, 1), 2),
        "server_cpu_cores": round((c1 - c0) / (w1 - w0), 2),
        "worker_busy_share": round((status["worker"]["busy_s"] - busy0) / (t_end - t_start), 3),
        "worker_forward_passes_total": status["worker"]["forward_passes"],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 1,2,4, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sessions", type=_int_list, default=[1, 2, 4, 8], help="e.g. 1,2,4,8")
    p.add_argument(
        "--strides", type=_int_list, default=None, help="e.g. 1,2,5,10 (default: the server's)"
    )
    p.add_argument("--stride", type=int, default=None, help="one stride (same as --strides N)")
    p.add_argument(
        "--steps", type=int, default=None, help="sampler K steps (default: the server's)"
    )
    p.add_argument("--guidance", choices=("on", "off"), default=None, help="default: the server's")
    p.add_argument("--no-guidance", action="store_true", help="same as --guidance off")
    p.add_argument("--max-batch", type=int, default=None, help="server max_batch (default 4)")
    p.add_argument(
        "--torch-threads",
        type=int,
        default=None,
        help="model worker torch threads (S2STREAM_MODEL_THREADS; default: the service's, 1)",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="model (default: the shipped checkpoints/s2fusion.pt; random weights without one)",
    )
    p.add_argument("--seconds", type=float, default=12.0)
    p.add_argument("--warmup", type=float, default=4.0)
    args = p.parse_args()
    sampler: dict[str, Any] = {}
    if args.guidance is not None or args.no_guidance:
        sampler["guidance"] = args.guidance == "on" and not args.no_guidance
    if args.steps is not None:
        sampler["steps"] = args.steps
    strides: list[int | None] = list(args.strides or [])
    if args.stride is not None:
        strides.append(args.stride)
    port = _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="s2bench-"))
    env = dict(os.environ, S2STREAM_DATA_DIR=str(tmp), S2STREAM_MAX_SESSIONS="16")
    if args.max_batch is not None:
        env["S2STREAM_MAX_BATCH"] = str(args.max_batch)
    if args.torch_threads is not None:  # the worker sets it in its own thread at start
        env["S2STREAM_MODEL_THREADS"] = str(args.torch_threads)
    ckpt = args.checkpoint or REPO / "checkpoints" / "s2fusion.pt"
    if args.checkpoint is not None and not ckpt.is_file():
        raise SystemExit(f"--checkpoint: no file at {ckpt}")
    model = ["--checkpoint", str(ckpt)] if ckpt.is_file() else ["--untrained"]
    proc = subprocess.Popen(
        [sys.executable, "-c", MAIN, "serve", *model, "--port", str(port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    rest = RestClient(f"http://127.0.0.1:{port}")
    load_before = os.getloadavg()
    try:
        _wait_healthy(rest, proc)
        status = rest.request("GET", "/v1/status")
        levels = [
            _run_level(rest, proc.pid, n, args.seconds, args.warmup, _with_stride(sampler, stride))
            for stride in strides or [None]
            for n in args.sessions
        ]
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    print(
        json.dumps(
            {
                "bench": "service_latency",
                "model": status["model"],
                "untrained": status["untrained"],
                "input": "demo.mcap via replay+hid (fake HID hub, real HID driver), 90 Hz, "
                "jitter 3 ms",
                "sampler_requested": sampler,
                "strides": strides or "server default",
                "torch_threads": args.torch_threads or "service default (1)",
                "max_batch": args.max_batch or 4,
                "seconds_per_level": args.seconds,
                "cpu_count": os.cpu_count(),
                "loadavg_before": [round(x, 2) for x in load_before],
                "loadavg_after": [round(x, 2) for x in os.getloadavg()],
                "command": " ".join(["bench/latency.py", *sys.argv[1:]]),
                "levels": levels,
            },
            indent=1,
        )
    )
    return 0


def _with_stride(sampler: dict[str, Any], stride: int | None) -> dict[str, Any]:
    return sampler if stride is None else {**sampler, "stride": stride}


def _wait_healthy(rest: RestClient, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 120
    while True:
        try:
            rest.request("GET", "/healthz")
            return
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("server did not start") from None
            time.sleep(0.1)


if __name__ == "__main__":
    urllib.request.getproxies = dict  # loopback only: never consult proxy settings
    sys.exit(main())
