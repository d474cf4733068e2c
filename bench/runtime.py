"""The runtime table: ms per `S2Fusion.sample` call (median, p90) under each model runtime
(`model.runtime`: torch eager, torch.compile, ONNX Runtime, int8), side by side in one run on the
same inputs, with each runtime's largest difference to eager torch and its build time.

Service settings: the shipped checkpoint, K = 1 step, no guidance, under torch.inference_mode,
inpainting with every frame before `window - stride` known (stride 1 and 4), scene feature given
(cached, as the sampler passes it). Batches of 1, 4 and 8 windows on one thread, and batch 1 on
two threads (torch threads for the torch runtimes, intra-op threads for ONNX Runtime). Inputs:
windows of the demo recording's trackers at different offsets (played back and forth); known
frames: eager torch's own motion for the window; scene: a flat floor under the head (values do
not change the cost).

The runtimes take turns in rounds of a few calls, so that load from other work on the machine
falls on all of them alike. Build times: "onnx" exports into an empty cache, then is built again
from that cache; "compile" uses torchinductor's on-disk cache as this machine has it (warm after
an earlier run; the JSON counts the files the build added to it), or an empty one with
--cold-compile. The first run on a machine compiles everything: minutes more.

    .venv/bin/python bench/runtime.py [--reps 30] [--runtimes torch,compile,onnx,int8]
        [--checkpoint checkpoints/s2fusion.pt] [--cold-compile] [--out bench/results/runtime.json]

Prints a markdown table and writes the JSON to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from model.checkpoint import load_checkpoint
from model.config import SamplerConfig
from model.rotations import quat_to_matrix
from model.runtime import RUNTIMES, WindowNets, make_nets
from model.s2fusion import S2Fusion
from model.sampler import with_sampling
from model.signals import normalize_window, tracker_features

REPO = Path(__file__).resolve().parents[1]

# (batch, stride, threads)
CASES = [(1, 1, 1), (1, 4, 1), (4, 1, 1), (4, 4, 1), (8, 1, 1), (8, 4, 1), (1, 1, 2), (1, 4, 2)]
ROUND = 5  # calls per runtime per turn
SEED = 0


def loadavg() -> str | None:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return None


def stats(ms: list[float]) -> dict[str, float]:
    return {
        "median_ms": round(statistics.median(ms), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
    }


# --- inputs ---------------------------------------------------------------------------------------


def demo_windows(model: S2Fusion, count: int) -> Tensor:
    """`count` windows (count, N, 54) of the demo recording's trackers, 10 frames apart; the
    recording is shorter than a window, so it plays forwards and backwards in turn (no jumps)."""
    from replay.reader import read_recording

    rec = read_recording(REPO / "assets" / "demo.mcap")
    pos = np.stack([f.positions for f in rec.frames]).astype(np.float32)
    quat = np.stack([f.orientations for f in rec.frames]).astype(np.float32)
    n = model.cfg.window
    bounce = np.concatenate([np.arange(len(pos)), np.arange(len(pos) - 2, 0, -1)])
    order = np.resize(bounce, n + 10 * count)
    out = []
    for i in range(count):
        idx = order[10 * i : 10 * i + n]
        rot = quat_to_matrix(torch.from_numpy(quat[idx]))
        rot_n, pos_n, _ = normalize_window(rot, torch.from_numpy(pos[idx]))
        out.append(tracker_features(rot_n, pos_n, model.cfg.fps).float())
    return torch.stack(out)


def floor_feature(model: S2Fusion, batch: int) -> Tensor | None:
    """The scene feature of a flat floor crop (2 m below the head, as the crop box sees it)."""
    if not model.uses_scene:
        return None
    g = torch.Generator().manual_seed(SEED)
    p = model.cfg.scene.n_points
    xz = (torch.rand(1, p, 2, generator=g) * 2 - 1) * model.cfg.scene.half_width
    points = torch.stack([xz[..., 0], torch.zeros(1, p), xz[..., 1]], dim=-1)
    with torch.inference_mode():
        feature = model.encode_scene(points)
    assert feature is not None
    return feature.expand(batch, -1).clone()


@dataclass
class Case:
    batch: int
    stride: int
    threads: int
    features: Tensor
    scene: Tensor | None
    known: Tensor
    known_mask: Tensor

    def call(self, model: S2Fusion, nets: WindowNets | None) -> Tensor:
        gens = [torch.Generator().manual_seed(SEED + i) for i in range(self.batch)]
        with torch.inference_mode():
            return model.sample(
                self.features,
                None,
                self.known,
                self.known_mask,
                gens,
                scene_feature=self.scene,
                sampling=one_step(model),
                nets=nets,
            )


def one_step(model: S2Fusion) -> SamplerConfig:
    """The service's sampling: one step, no guidance."""
    return with_sampling(model.sampling, steps=1, guidance=False)


def make_case(model: S2Fusion, windows: Tensor, batch: int, stride: int, threads: int) -> Case:
    n = model.cfg.window
    features = windows[:batch]
    scene = floor_feature(model, batch)
    empty = torch.zeros(batch, n, dtype=torch.bool)
    blank = torch.zeros(batch, n, 132)
    gens = [torch.Generator().manual_seed(SEED + 100 + i) for i in range(batch)]
    with torch.inference_mode():  # the known frames: what eager torch makes of the window
        known = model.sample(
            features, None, blank, empty, gens, scene_feature=scene, sampling=one_step(model)
        )
    mask = torch.zeros(batch, n, dtype=torch.bool)
    mask[:, : n - stride] = True
    return Case(batch, stride, threads, features, scene, known.clone(), mask)


# --- builds ---------------------------------------------------------------------------------------


def inductor_cache_files() -> int:
    """Files in torchinductor's on-disk cache (a build that adds none compiled nothing anew)."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    d = Path(cache_dir())
    return sum(1 for f in d.rglob("*") if f.is_file()) if d.is_dir() else 0


def build_all(
    model: S2Fusion, runtimes: list[str], threads: set[int], cache: Path
) -> tuple[dict[tuple[str, int], WindowNets | None], dict[str, Any]]:
    """Every runtime's nets per thread count, and how long each took to build."""
    nets: dict[tuple[str, int], WindowNets | None] = {}
    info: dict[str, Any] = {}
    for rt in runtimes:
        if rt == "torch":
            for t in threads:
                nets[rt, t] = None  # the eager path itself (TorchNets gives the same numbers)
            info[rt] = {"build_s": 0.0}
            continue
        entry: dict[str, Any] = {}
        files = inductor_cache_files() if rt == "compile" else 0
        t0 = time.perf_counter()
        first = make_nets(model, rt, threads=1, cache_dir=cache if rt == "onnx" else None)
        entry["build_s"] = round(time.perf_counter() - t0, 2)
        if rt == "compile":
            entry["inductor_cache_new_files"] = inductor_cache_files() - files
        if rt == "onnx":
            t0 = time.perf_counter()
            first = make_nets(model, rt, threads=1, cache_dir=cache)  # now from the cache
            entry["cached_build_s"] = round(time.perf_counter() - t0, 3)
        for t in threads:
            if rt == "onnx" and t != 1:  # sessions with their own intra-op thread count
                nets[rt, t] = make_nets(model, rt, threads=t, cache_dir=cache)
            else:
                nets[rt, t] = first
        info[rt] = entry
        print(f"built {rt}: {entry}", file=sys.stderr, flush=True)
    return nets, info


# --- timing ---------------------------------------------------------------------------------------


def _caller(model: S2Fusion, case: Case, nets: WindowNets | None) -> Callable[[], Tensor]:
    return lambda: case.call(model, nets)


def time_case(
    model: S2Fusion,
    case: Case,
    nets: dict[tuple[str, int], WindowNets | None],
    runtimes: list[str],
    reps: int,
) -> list[dict[str, Any]]:
    torch.set_num_threads(case.threads)
    calls = {rt: _caller(model, case, nets[rt, case.threads]) for rt in runtimes}
    reference = case.call(model, None)
    outputs = {rt: fn() for rt, fn in calls.items()}  # also the warm-up call
    times: dict[str, list[float]] = {rt: [] for rt in runtimes}
    while any(len(v) < reps for v in times.values()):
        for rt, fn in calls.items():
            for _ in range(min(ROUND, reps - len(times[rt]))):
                t0 = time.perf_counter()
                fn()
                times[rt].append((time.perf_counter() - t0) * 1e3)
    rows = []
    for rt in runtimes:
        s = stats(times[rt])
        rows.append(
            {
                "runtime": rt,
                "batch": case.batch,
                "stride": case.stride,
                "threads": case.threads,
                **s,
                "median_ms_per_window": round(s["median_ms"] / case.batch, 3),
                "max_abs_diff": float((outputs[rt] - reference).abs().max()),
            }
        )
    return rows


def _key(row: dict[str, Any]) -> tuple[int, int, int]:
    return row["batch"], row["stride"], row["threads"]


def table(rows: list[dict[str, Any]], runtimes: list[str]) -> str:
    head = "| batch | stride | threads | " + " | ".join(runtimes) + " |"
    lines = [head, "|" + "---|" * (3 + len(runtimes))]
    keys = sorted({_key(r) for r in rows}, key=CASES.index)
    for key in keys:
        cells = []
        for rt in runtimes:
            r = next(x for x in rows if _key(x) == key and x["runtime"] == rt)
            cells.append(f"{r['median_ms']:.1f} / {r['p90_ms']:.1f}")
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "s2fusion.pt")
    p.add_argument("--reps", type=int, default=30, help="timed calls per runtime and case")
    p.add_argument("--runtimes", default=",".join(RUNTIMES), help="comma-separated, of RUNTIMES")
    p.add_argument("--cold-compile", action="store_true", help="compile into an empty cache")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "runtime.json")
    args = p.parse_args(argv)
    runtimes = [r for r in args.runtimes.split(",") if r]
    unknown = sorted(set(runtimes) - set(RUNTIMES))
    if unknown or "torch" not in runtimes:
        raise SystemExit(f"--runtimes: need 'torch' and names from {RUNTIMES}, got {runtimes}")
    if args.reps < 3:
        raise SystemExit("--reps must be >= 3")
    load_before = loadavg()
    t_start = time.perf_counter()
    torch.set_num_threads(1)
    model, meta = load_checkpoint(args.checkpoint)
    if not isinstance(model, S2Fusion):
        raise SystemExit(f"{args.checkpoint}: a {type(model).__name__} runs only with 'torch'")
    with tempfile.TemporaryDirectory(prefix="s2-runtime-") as tmp:
        if args.cold_compile:
            os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(Path(tmp) / "inductor")
        nets, builds = build_all(model, runtimes, {t for _, _, t in CASES}, Path(tmp) / "onnx")
        windows = demo_windows(model, max(b for b, _, _ in CASES))
        rows: list[dict[str, Any]] = []
        for b, stride, threads in CASES:
            case = make_case(model, windows, b, stride, threads)
            rows += time_case(model, case, nets, runtimes, args.reps)
            print(f"timed batch {b} stride {stride} threads {threads}", file=sys.stderr, flush=True)
    torch.set_num_threads(1)
    for rt in runtimes:
        builds[rt]["max_abs_diff"] = max(r["max_abs_diff"] for r in rows if r["runtime"] == rt)
    result = {
        "checkpoint": _shown(args.checkpoint),
        "sha256": meta.get("sha256"),
        "settings": {"steps": 1, "guidance": False, "reps": args.reps, "round": ROUND},
        "torch": torch.__version__,
        "onnxruntime": _version("onnxruntime"),
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
        },
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
        "wall_s": round(time.perf_counter() - t_start, 1),
        "builds": builds,
        "cases": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(table(rows, runtimes))
    summary = ("loadavg_before", "loadavg_after", "wall_s", "builds")
    print(json.dumps({k: result[k] for k in summary}, indent=2))
    return 0


def _shown(path: Path) -> str:
    return str(path.relative_to(REPO) if path.resolve().is_relative_to(REPO) else path)


def _version(package: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return None


if __name__ == "__main__":
    raise SystemExit(main())
