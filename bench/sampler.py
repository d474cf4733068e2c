"""Sampler cost: ms per window (median, p90) for the `realtime` and `paper` configs, K steps in
{1, 2, 5, 10, 20}, with and without guidance, on 1 and 2 torch threads; beside a large matmul timed
in the same run, so each figure also reads as a fraction of the machine's achieved FLOP rate.

Weights are random (cost does not depend on them). One window = prior sample + K denoiser passes
(+ guidance: FK, penetration against the cropped scene, phase through the PAE, and their
backward), with the scene feature already cached, as in the streaming sampler. Also timed: the
scene encoder alone, and whole StreamingSampler runs (features, crop, sampling, publishing).

Usage: .venv/bin/python bench/sampler.py [--reps-realtime 5] [--reps-paper 2]; prints one JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from model.config import get_config
from model.rotations import quat_to_matrix
from model.s2fusion import S2Fusion
from model.sampler import StreamingSampler, with_sampling
from model.scene import Scene, crop_scene
from model.signals import normalize_window, tracker_features

STEPS = (1, 2, 5, 10, 20)
THREADS = (1, 2)
MATMUL_N = 2048
MATMUL_LOCAL_N = 1024  # the per-case reference: shorter, still at the BLAS plateau


def _timed(fn: Callable[[], object], reps: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _stats(ms: list[float]) -> dict[str, float]:
    return {
        "median_ms": round(statistics.median(ms), 3),
        "p90_ms": round(float(np.percentile(ms, 90)), 3),
    }


def matmul_gflops(n: int = MATMUL_N, reps: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    ms = statistics.median(_timed(lambda: a @ b, reps, warmup=2))
    return 2 * n**3 / (ms * 1e-3) / 1e9


def walking_trackers(t: int) -> tuple[np.ndarray, np.ndarray]:
    """Head and hands moving forward at 1 m/s with a small sway (world poses)."""
    frames = np.arange(t) / 30.0
    pos = np.tile(np.array([[0.0, 1.6, 0.0], [0.3, 1.0, 0.1], [-0.3, 1.0, 0.1]]), (t, 1, 1))
    pos[:, :, 2] += frames[:, None]
    pos[:, :, 0] += 0.03 * np.sin(2 * np.pi * frames)[:, None]
    quat = np.zeros((t, 3, 4))
    quat[..., 3] = 1.0
    return pos.astype(np.float32), quat.astype(np.float32)


def floor_scene(n: int = 20000, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-4, 4, n), np.zeros(n), rng.uniform(-4, 8, n)])
    return Scene(points=pts.astype(np.float32), floor_height=0.0, name="bench-floor")


def window_inputs(model: S2Fusion, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """One window's signal (1, N, 54) and cropped scene (1, P, 3), as the sampler builds them."""
    n = model.cfg.window
    pos, quat = walking_trackers(n)
    rot = quat_to_matrix(torch.from_numpy(quat))
    rot_n, pos_n, frame = normalize_window(rot, torch.from_numpy(pos))
    features = tracker_features(rot_n, pos_n, model.cfg.fps)[None].float()
    origin = frame.origin.numpy()
    points = crop_scene(scene.points, pos[:, 0], model.cfg.scene.n_points, origin=origin)
    return features, torch.from_numpy(points)[None]


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of one call. The fused inference path of the transformer layers is invisible to the
    counter, so it is switched off while counting (it does the same arithmetic)."""
    counter = FlopCounterMode(display=False)
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with counter:
            fn()
    finally:
        torch.backends.mha.set_fastpath_enabled(True)
    return int(counter.get_total_flops())


def bench_config(name: str, reps: int, scene: Scene, peak: dict[int, float]) -> dict[str, object]:
    torch.manual_seed(0)
    run = get_config(name)
    model = S2Fusion(run.model, run.sampler).eval()
    features, points = window_inputs(model, scene)
    with torch.no_grad():
        feature = model.encode_scene(points)

    def window(steps: int, guided: bool) -> Callable[[], object]:
        gen = torch.Generator().manual_seed(0)
        sp = with_sampling(model.sampling, steps=steps, guidance=guided)
        return lambda: model.sample(
            features, points, generator=gen, scene_feature=feature, sampling=sp
        )

    cases = [(k, g) for k in STEPS for g in (False, True)]
    gflop = {case: count_flops(window(*case)) / 1e9 for case in cases}  # same for any threads
    rows: list[dict[str, object]] = []
    scene_ms: dict[str, dict[str, float]] = {}
    for threads in THREADS:
        torch.set_num_threads(threads)
        with torch.no_grad():
            scene_ms[str(threads)] = _stats(_timed(lambda: model.encode_scene(points), 3))
        for steps, guided in cases:
            # The machine is shared: the matmul reference is re-timed beside every case.
            local_peak = matmul_gflops(MATMUL_LOCAL_N, reps=3)
            ms = _timed(window(steps, guided), reps)
            achieved = gflop[(steps, guided)] / (statistics.median(ms) * 1e-3)
            rows.append(
                {
                    "threads": threads,
                    "steps": steps,
                    "guidance": guided,
                    **_stats(ms),
                    "gflop": round(gflop[(steps, guided)], 4),
                    "achieved_gflops": round(achieved, 2),
                    "matmul_gflops_beside": round(local_peak, 2),
                    "fraction_of_matmul": round(achieved / local_peak, 4),
                    "fraction_of_matmul_start": round(achieved / peak[threads], 4),
                }
            )
    params = sum(p.numel() for p in model.parameters())
    return {"params": params, "reps": reps, "scene_encode": scene_ms, "windows": rows}


def bench_streaming(name: str, scene: Scene, frames: int) -> dict[str, object]:
    """Whole sampler runs at the config's own stride and K, guidance on."""
    torch.manual_seed(0)
    run = get_config(name)
    model = S2Fusion(run.model, run.sampler).eval()
    pos, quat = walking_trackers(frames)
    out: dict[str, object] = {"stride": model.sampling.stride, "steps": model.sampling.steps}
    for threads in THREADS:
        torch.set_num_threads(threads)
        sampler = StreamingSampler(model, scene, seed=0)
        run_ms = []
        for t in range(frames):
            t0 = time.perf_counter()
            published = sampler.push(pos[t], quat[t])
            if published:
                run_ms.append((time.perf_counter() - t0) * 1e3)
        budget = 1e3 * model.sampling.stride / model.cfg.fps
        out[str(threads)] = {
            **_stats(run_ms[1:] or run_ms),  # the first run also fills the scene cache
            "runs": len(run_ms),
            "scene_encodes": sampler.scene_encodes,
            "budget_ms": round(budget, 1),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps-realtime", type=int, default=5)
    parser.add_argument("--reps-paper", type=int, default=2)
    parser.add_argument("--stream-frames", type=int, default=150)
    args = parser.parse_args()
    t0 = time.perf_counter()
    scene = floor_scene()
    peak = {}
    for threads in THREADS:
        torch.set_num_threads(threads)
        peak[threads] = round(matmul_gflops(), 2)
    result = {
        "bench": "sampler",
        "machine": {
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "torch": torch.__version__,
            "load_avg_1m": round(os.getloadavg()[0], 2),
        },
        "matmul": {"n": MATMUL_N, "gflops_by_threads": peak},
        "window": get_config("realtime").model.window,
        "configs": {
            "realtime": bench_config("realtime", args.reps_realtime, scene, peak),
            "paper": bench_config("paper", args.reps_paper, scene, peak),
        },
        "streaming": {
            "realtime": bench_streaming("realtime", scene, args.stream_frames),
        },
    }
    peak_after = {}
    for threads in THREADS:  # the machine is shared: a second reading shows drift during the run
        torch.set_num_threads(threads)
        peak_after[threads] = round(matmul_gflops(), 2)
    result["matmul"]["gflops_by_threads_after"] = peak_after  # type: ignore[index]
    result["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
