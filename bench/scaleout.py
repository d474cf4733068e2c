"""Scale-out: sessions against the Ray Serve backend with 1 and 2 replicas, beside the in-process
backend, in one run on this machine; then a replica killed under load. Prints one JSON object.

Each configuration is a real `s2stream serve` (bench/latency_server.py) playing the same replayed
inputs (bench/latency_inputs.py: CMU subject 02 clips from ../shared/data, else the demo walk at
offsets) through `replay+hid:` sessions with a WebSocket subscriber each (bench/latency_level.py).
Ray is one local cluster started here (`ray.init`, this machine's cores); the Ray servers join it
(`S2STREAM_RAY_ADDRESS`) and deploy their own application.

Figures per configuration and session count: end-to-end (t_capture → t_publish) and model-stage
(t_model_start → t_model_end) p50/p99 in ms, frames per second per session, drops, and the model
stride. `hop_ms`: what the Ray hop adds to the model stage's p50 against the in-process backend at
the same session count. `kill`: with the largest session count against the largest replica count,
one replica is SIGKILLed mid-run; per session, the longest gap between received frames around the
kill (how long its windows took to be served again), the frames flagged `model_restart`, and how
long Serve took until every replica answered again.

    .venv/bin/python bench/scaleout.py --sessions 1,2,4 --replicas 1,2 \
        --out bench/results/scaleout.json
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.latency import emit, int_list, positive  # noqa: E402
from bench.latency_inputs import BenchInput, make_inputs  # noqa: E402
from bench.latency_level import LevelRun, Player, Timing, run_level  # noqa: E402
from bench.latency_report import stats  # noqa: E402
from bench.latency_server import Server, ServerSpec  # noqa: E402

NS = 1_000_000_000
# A Ray server deploys its replicas before it answers: Serve's controller, the replicas' start
# and their runtime take minutes on a loaded 2-core machine.
SERVER_START_S = 900.0
RESTART = 32  # FrameFlag.MODEL_RESTART (docs/protocol.md, frame flags)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    import ray
    from ray import serve

    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    try:
        with tempfile.TemporaryDirectory(prefix="s2-scaleout-") as tmp:
            result = _run(args, Path(tmp), str(ray.get_runtime_context().gcs_address), serve)
    finally:
        serve.shutdown()
        ray.shutdown()
    emit(result, args.out, _log)
    return 0


def _run(args: argparse.Namespace, tmp: Path, gcs: str, serve: Any) -> dict[str, Any]:
    kind, inputs = make_inputs(tmp / "inputs", max(args.sessions), max_clip_s=args.max_clip_s)
    _log(kind)
    timing = Timing(args.warmup, args.seconds)
    common = {"S2STREAM_MODEL_RUNTIME": args.runtime, "S2STREAM_LATENCY_BUDGET_MS": "100"}
    configs: list[tuple[str, dict[str, str]]] = [
        ("inprocess", {"S2STREAM_MODEL_BACKEND": "inprocess"})
    ]
    for r in args.replicas:
        configs.append((f"ray-{r}", {
            "S2STREAM_MODEL_BACKEND": "ray", "S2STREAM_RAY_ADDRESS": gcs,
            "S2STREAM_RAY_APP": f"bench-{r}", "S2STREAM_RAY_REPLICAS": str(r),
            "S2STREAM_RAY_REPLICA_CPUS": str(args.replica_cpus),
            "S2STREAM_RAY_BATCH_CALLS": str(args.batch_calls),
        }))  # fmt: skip
    loadavg_before = os.getloadavg()
    sections: dict[str, Any] = {}
    kill: dict[str, Any] | None = None
    for label, env in configs:
        spec = ServerSpec(label, REPO, {**common, **env})
        _log(f"starting the {label} server")
        log = tmp / f"{label}.log"  # every server shares `tmp`: the inputs must lie in it
        with Server(
            spec, checkpoint=args.checkpoint, data_dir=tmp, log=log, start_timeout_s=SERVER_START_S
        ) as srv:
            levels = [_level(srv, label, inputs, n, timing, args) for n in args.sessions]
            if label == configs[-1][0] and label.startswith("ray") and not args.no_kill:
                kill = _kill_run(srv, label, inputs, max(args.sessions), timing, args, serve)
        sections[label] = {"server_env": env, "levels": levels}
        if label.startswith("ray"):
            serve.delete(env["S2STREAM_RAY_APP"])
    return {
        "settings": {
            "seconds_per_level": args.seconds, "warmup_s": args.warmup, "runtime": args.runtime,
            "replica_cpus": args.replica_cpus, "batch_calls": args.batch_calls,
            "checkpoint": str(args.checkpoint), "cpus": os.cpu_count(),
        },
        "inputs": kind,
        "loadavg_before": [round(x, 2) for x in loadavg_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "configs": sections,
        "hop_ms": _hops(sections),
        "kill": kill,
    }  # fmt: skip


def _level(
    srv: Server, label: str, inputs: list[BenchInput], n: int, timing: Timing,
    args: argparse.Namespace,
) -> dict[str, Any]:  # fmt: skip
    _log(f"{label}: {n} session(s), {timing.seconds:g} s after a {timing.warmup_s:g} s warm-up")
    run = _play(srv, label, inputs, n, timing, args)
    fig = _figures(run)
    e2e, model = fig["end_to_end_ms"], fig["model_ms"]
    _log(f"{label} × {n}: end to end p50 {e2e['p50']} p99 {e2e['p99']} ms, model p50 "
         f"{model['p50']} ms, {fig['frames_per_s_min']} fps min")  # fmt: skip
    return {"sessions": n, **fig}


def _play(
    srv: Server, label: str, inputs: list[BenchInput], n: int, timing: Timing,
    args: argparse.Namespace,
) -> LevelRun:  # fmt: skip
    sessions = [(inputs[i], i) for i in range(n)]
    return run_level(
        srv, f"{label} {n}", sessions, sampler={}, scene=args.scene, player=Player(),
        timing=timing, rng=np.random.default_rng(0),
    )  # fmt: skip


def _figures(run: LevelRun) -> dict[str, Any]:
    """Latency and throughput over the measured span."""
    assert run.start is not None and run.end is not None
    t0, t1 = run.start.t_ns, run.end.t_ns
    e2e, model, fps, strides = [], [], [], []
    for s in run.sessions:
        log = s.frames
        recv = log.column("t_receive_ns")
        m = (recv >= t0) & (recv <= t1)
        e2e.append((log.column("t_publish_ns") - log.column("t_capture_ns"))[m] / 1e6)
        model.append((log.column("t_model_end_ns") - log.column("t_model_start_ns"))[m] / 1e6)
        fps.append(float(m.sum()) / max(1e-9, (t1 - t0) / NS))
        strides.append(log.column("stride")[m])
    cat = np.concatenate
    return {
        "sessions_ran": len(run.sessions),
        "refused_503": run.refused_503,
        "create_errors": run.create_errors,
        "end_to_end_ms": stats(cat(e2e)) if e2e else stats(np.zeros(0)),
        "model_ms": stats(cat(model)) if model else stats(np.zeros(0)),
        "frames_per_s_min": round(min(fps), 1) if fps else None,
        "stride_max": int(cat(strides).max()) if strides and cat(strides).size else None,
        "final_states": sorted(str(s.info_end.get("state")) for s in run.sessions),
        "loadavg_after": [round(x, 2) for x in run.loadavg_after],
    }


def _hops(sections: dict[str, Any]) -> dict[str, Any]:
    """Model-stage p50 of each Ray configuration minus the in-process one's, per session count."""
    base = {lv["sessions"]: lv["model_ms"]["p50"] for lv in sections["inprocess"]["levels"]}
    out: dict[str, Any] = {}
    for label, sec in sections.items():
        if label == "inprocess":
            continue
        out[label] = {
            str(lv["sessions"]): None
            if lv["model_ms"]["p50"] is None or base.get(lv["sessions"]) is None
            else round(lv["model_ms"]["p50"] - base[lv["sessions"]], 2)
            for lv in sec["levels"]
        }
    return out


def _kill_run(
    srv: Server, label: str, inputs: list[BenchInput], n: int, timing: Timing,
    args: argparse.Namespace, serve: Any,
) -> dict[str, Any]:  # fmt: skip
    """`n` sessions; a third of the way into the measured span one replica is SIGKILLed."""
    app = srv.spec.env["S2STREAM_RAY_APP"]
    replicas = int(srv.spec.env["S2STREAM_RAY_REPLICAS"])
    handle = serve.get_app_handle(app)
    pids = _replica_pids(handle, replicas)
    victim = pids[0]
    killed: dict[str, Any] = {}

    def kill() -> None:
        killed["t_ns"] = time.monotonic_ns()
        os.kill(victim, signal.SIGKILL)
        _log(f"{label}: killed replica pid {victim}")
        killed["all_back_s"] = _until_all_answer(handle, replicas, victim, killed["t_ns"])

    timer = threading.Timer(timing.warmup_s + timing.seconds / 3, kill)
    timer.start()
    run = _play(srv, f"{label} kill", inputs, n, timing, args)
    timer.join()
    t_kill = killed["t_ns"]
    per_session = []
    for s in run.sessions:
        recv = s.frames.column("t_receive_ns")
        flags = s.frames.column("flags")
        around = recv[(recv >= t_kill - NS) & (recv <= t_kill + 60 * NS)]
        gaps = np.diff(around) / 1e6 if len(around) > 1 else np.zeros(0)
        after = recv[recv > t_kill]
        per_session.append({
            "longest_gap_ms": round(float(gaps.max()), 1) if gaps.size else None,
            "first_frame_after_kill_ms": (
                round((after[0] - t_kill) / 1e6, 1) if after.size else None
            ),
            "model_restart_frames": int(((flags & RESTART) != 0).sum()),
            "final_state": str(s.info_end.get("state")),
        })  # fmt: skip
    gaps = [p["longest_gap_ms"] for p in per_session if p["longest_gap_ms"] is not None]
    return {
        "config": label,
        "sessions": n,
        "replicas": replicas,
        "killed_pid": victim,
        "replica_pids_before": pids,
        "all_replicas_answer_again_s": killed.get("all_back_s"),
        "longest_gap_ms": {"max": max(gaps, default=None),
                           "median": float(np.median(gaps)) if gaps else None},
        "sessions_detail": per_session,
        "after_kill": _figures(run),
    }  # fmt: skip


def _replica_pids(handle: Any, replicas: int, tries: int = 200) -> list[int]:
    """The replicas' pids (pings are routed to any replica: ask until each has answered)."""
    pids: set[int] = set()
    for _ in range(tries):
        pids.add(int(handle.ping.remote().result(timeout_s=30)["pid"]))
        if len(pids) == replicas:
            break
    return sorted(pids)


def _until_all_answer(handle: Any, replicas: int, victim: int, t0: int) -> float | None:
    """Seconds from the kill until `replicas` live pids (none the victim's) answer pings."""
    deadline = time.monotonic() + 120
    seen: set[int] = set()
    while time.monotonic() < deadline:
        try:
            pid = int(handle.ping.remote().result(timeout_s=5)["pid"])
        except Exception:
            time.sleep(0.1)
            continue
        if pid != victim:
            seen.add(pid)
        if len(seen) == replicas:
            return round((time.monotonic_ns() - t0) / NS, 2)
        time.sleep(0.05)
    return None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--sessions", type=int_list, default=[1, 2, 4], help="session counts: 1,2,4")
    p.add_argument("--replicas", type=int_list, default=[1, 2], help="replica counts, e.g. 1,2")
    p.add_argument("--seconds", type=positive, default=30.0, help="measured per level")
    p.add_argument("--warmup", type=positive, default=8.0, help="before measuring (≥ 4.5)")
    p.add_argument("--runtime", default="onnx", help="model_runtime of every server")
    p.add_argument("--replica-cpus", type=float, default=0.5, help="ray_replica_cpus")
    p.add_argument("--batch-calls", type=int, default=1, help="ray_batch_calls")
    p.add_argument("--scene", default="simple_room")
    p.add_argument("--max-clip-s", type=float, default=12.0)
    p.add_argument("--no-kill", action="store_true", help="skip the killed-replica run")
    p.add_argument(
        "--checkpoint", type=Path, default=REPO / "checkpoints" / "s2fusion.pt",
        help="the model of every server",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="write the JSON here (else stdout)")
    return p


def _log(msg: str) -> None:
    print(f"[scaleout {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
