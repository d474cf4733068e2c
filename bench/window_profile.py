"""Where one streaming window's time goes: stride-1 windows of the `realtime` config (random
weights: cost does not depend on them), K=1, guidance off unless asked, the demo recording's
assembled frames looped as input, against the built-in `simple_room` scene.

Stages are timed by wrapping the functions the sampler calls (inclusive times, ms per window,
median and p90 over the timed windows): prepare (window arrays, features, scene crop/encode,
known frames), sample (condition with PAE, prior decoder, denoiser, the rest of the diffusion
loop), finish (publishing: FK, PoseFrames) and the worker's PublishedFrame conversion. A stage
missing from the code under test is left out. Run it on two source trees (PYTHONPATH) to compare.

    .venv/bin/python bench/window_profile.py [--windows 200] [--threads 1] [--steps 1]
        [--stride 1] [--guidance]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]

# (module, attribute path, stage name): wrapped where present.
TARGETS = [
    ("model.sampler", "StreamingSampler.prepare", "prepare"),
    ("model.sampler", "StreamingSampler._window_arrays", "prepare.window_arrays"),
    ("model.sampler", "StreamingSampler._features", "prepare.features"),
    ("model.sampler", "normalize_window", "prepare.normalize"),
    ("model.sampler", "tracker_features", "prepare.tracker_features"),
    ("model.sampler", "StreamingSampler._scene_for", "prepare.scene"),
    ("model.sampler", "crop_scene", "prepare.scene.crop"),
    ("model.s2fusion", "S2Fusion.encode_scene", "scene_encode"),
    ("model.sampler", "StreamingSampler._known", "prepare.known"),
    ("model.sampler", "sample_batch", "sample"),
    ("model.s2fusion", "S2Fusion.condition", "sample.condition"),
    ("model.prior", "MotionPrior.sample", "sample.prior"),
    ("model.diffusion", "Diffusion.sample", "sample.diffusion"),
    ("model.denoiser", "Denoiser.forward", "sample.diffusion.denoiser"),
    ("model.sampler", "StreamingSampler.finish", "finish"),
    ("model.sampler", "forward_kinematics", "finish.fk"),
    ("service.worker", "ModelWorker._frame", "worker_frame"),
]


def _wrap(times: dict[str, list[float]], name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(fn)
    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter_ns()
        try:
            return fn(*args, **kwargs)
        finally:
            times[name].append((time.perf_counter_ns() - t0) / 1e6)

    return timed


def instrument(times: dict[str, list[float]]) -> list[str]:
    import importlib

    found = []
    for module_name, path, stage in TARGETS:
        owner: Any = importlib.import_module(module_name)
        *parents, attr = path.split(".")
        for p in parents:
            owner = getattr(owner, p)
        fn = owner.__dict__.get(attr) if isinstance(owner, type) else getattr(owner, attr, None)
        if fn is None:
            continue
        setattr(owner, attr, _wrap(times, stage, fn))
        found.append(stage)
    return found


def demo_frames() -> tuple[np.ndarray, np.ndarray]:
    from replay.reader import read_recording

    rec = read_recording(REPO / "assets" / "demo.mcap")
    pos = np.stack([f.positions for f in rec.frames]).astype(np.float32)
    quat = np.stack([f.orientations for f in rec.frames]).astype(np.float32)
    return pos, quat


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=1)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--guidance", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    from model.config import get_config
    from model.s2fusion import S2Fusion
    from model.sampler import StreamingSampler
    from service.scenes import SceneStore
    from service.worker import ModelJob, ModelWorker

    times: dict[str, list[float]] = defaultdict(list)
    stages = instrument(times)
    torch.manual_seed(0)
    model = S2Fusion(get_config("realtime")).eval()
    store = SceneStore(Path(tempfile.mkdtemp(prefix="s2-profile-")), n_points=100_000)
    store.builtin()
    scene = store.resolve("simple_room").scene
    sampler = StreamingSampler(
        model, scene, seed=0, stride=args.stride, guidance=args.guidance, steps=args.steps
    )
    worker = ModelWorker()
    job = ModelJob(make_sampler=lambda: sampler, deliver=lambda f: None, on_error=print)
    pos, quat = demo_frames()
    n_total = model.cfg.window + args.windows * args.stride
    window_ms: list[float] = []
    encodes_before = 0
    for t in range(n_total):
        i = t % len(pos)
        job.meta.append(_meta(t))
        t0 = time.perf_counter_ns()
        out = sampler.push(pos[i], quat[i], t)
        for frame in out:
            worker._frame(job, frame, 0, 1)
        if out and t >= model.cfg.window:
            window_ms.append((time.perf_counter_ns() - t0) / 1e6)
        if t + 1 == model.cfg.window:  # warm-up done: drop its timings
            times.clear()
            encodes_before = sampler.scene_encodes
    stats = {k: _stats(v, len(window_ms)) for k, v in sorted(times.items())}
    print(
        json.dumps(
            {
                "bench": "window_profile",
                "config": "realtime",
                "stride": args.stride,
                "steps": args.steps,
                "guidance": args.guidance,
                "threads": args.threads,
                "windows": len(window_ms),
                "scene_encodes": sampler.scene_encodes - encodes_before,
                "loadavg": [round(x, 2) for x in os.getloadavg()],
                "source": str(Path(sys.modules["model.sampler"].__file__ or "").parent.parent),
                "stages_found": stages,
                "window_ms": _stats(window_ms, len(window_ms)),
                "stages_ms": stats,
            }
        )
    )
    return 0


def _meta(t: int) -> Any:
    from service.worker import _Meta

    return _Meta(t, t, 0, None)


def _stats(ms: list[float], windows: int) -> dict[str, float]:
    if not ms:
        return {}
    a = np.asarray(ms)
    # Per window: a stage called several times per window (the denoiser at K > 1) is summed.
    per = a.sum() / max(windows, 1)
    return {
        "calls_per_window": round(len(a) / max(windows, 1), 2),
        "median_ms": round(float(np.median(a)), 3),
        "p90_ms": round(float(np.percentile(a, 90)), 3),
        "mean_ms_per_window": round(float(per), 3),
    }


if __name__ == "__main__":
    sys.exit(main())
