"""Where a streaming window's time goes, per stage and per model part, for one session and for
batches of several sessions, as the service runs them.

Each level puts B sessions (distinct inputs: the demo recording's assembled frames, looped, from
a different offset per session, so their scene crops differ) through the service's path: every
session's sampler takes its new frame and `prepare`s its window, ONE `InProcessBackend().run`
samples and publishes the batch (scene crops missing from its shared cache encoded first), each
sampler `commit`s its result and the worker converts the frames (`ModelWorker._frame`). Defaults
are the service's: the shipped `checkpoints/s2fusion.pt` (the realtime config with random weights
when it is absent: cost does not depend on the weights), stride 1, one respaced step, guidance
off, one torch thread, the built-in `simple_room` scene.

Stages are timed by wrapping the functions the path calls, by name (a name missing from the code
under test leaves its stage at zero and is listed under `stages_missing`). A wrapped call's time
excludes the wrapped calls inside it, so "rest of the diffusion loop" is `Diffusion.sample` less
the denoiser and "rest of publishing" is `publish_window` less FK, arm alignment and the
conversion of the wrists' quaternions (counted with the window's, in prepare). "Python
overhead" is a batch's wall time less every leaf stage: the wrapping functions' own code (prepare,
sample_batch, S2Fusion.sample), tensor stacking, noise generators and the loop itself. Figures are
ms per window (a batch's time divided by B): mean, median and p90 over the timed batches; the
table shows means, which add up to the mean window (a scene crop and its encoding happen in few
windows, so their median is the cost of a window without them). ms per batch as well, and the
window's CPU time (this thread's: on a shared machine the wall time also holds the waits for a
core). The levels take turns, a few batches each, so a change in the machine's load falls on all
of them alike. Run it on two source trees (PYTHONPATH) to compare them.

    .venv/bin/python bench/window_profile.py [--windows 100] [--batches 1,2,4,8] [--threads 1]
        [--runtime torch] [--checkpoint PATH] [--steps 1] [--stride 1] [--guidance]
        [--out bench/results/window_profile.json]

Prints the JSON result (or writes it to --out) and a per-window table (markdown) on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import inspect
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the repository's packages first
    sys.path.insert(0, str(REPO))

# (module, attribute path, stage): wrapped where present. Two names of one function (the backend
# imports sample_batch and publish_window by name) share a stage.
TARGETS = [
    ("model.sampler", "StreamingSampler.add", "frame_in"),
    ("model.sampler", "quat_to_matrix", "quat_to_matrix"),
    ("model.sampler", "normalize_window", "normalize"),
    ("model.sampler", "tracker_features", "tracker_features"),
    ("model.sampler", "StreamingSampler._scene_for", "scene_crop"),
    ("model.sampler", "StreamingSampler._known", "known_frames"),
    ("model.sampler", "_scene_features", "scene_cache"),
    ("model.s2fusion", "S2Fusion.encode_scene", "scene_encode"),
    ("model.s2fusion", "S2Fusion.condition", "condition"),
    ("model.prior", "MotionPrior.sample", "prior"),
    ("model.prior", "MotionPrior.decode", "prior"),
    ("model.denoiser", "Denoiser.forward", "denoiser"),
    ("model.diffusion", "Diffusion.sample", "diffusion_rest"),
    ("model.sampler", "forward_kinematics", "fk"),
    ("model.sampler", "align_arms", "align_arms"),
    ("model.sampler", "publish_window", "publish_rest"),
    ("service.backend.inprocess", "publish_window", "publish_rest"),
    ("model.sampler", "StreamingSampler.commit", "commit"),
    ("service.worker", "ModelWorker._frame", "worker_frame"),
    # Containers: their own time is part of the Python overhead (shown apart in the JSON).
    ("model.sampler", "StreamingSampler.prepare", "prepare_self"),
    ("model.sampler", "sample_batch", "sample_batch_self"),
    ("service.backend.inprocess", "sample_batch", "sample_batch_self"),
    ("model.s2fusion", "S2Fusion.sample", "s2fusion_sample_self"),
    ("service.backend.inprocess", "InProcessBackend.run", "backend_run_self"),
]
# A runtime's networks (`model.runtime.make_nets`): methods wrapped on the object it builds.
NETS_METHODS = {
    "condition": "condition",
    "prior_decode": "prior",
    "denoise": "denoiser",
    "encode_scene": "scene_encode",
}
# The table's rows (leaf stages), in the order a window runs them.
LEAVES = [
    ("frame_in", "frame in (ring)"),
    ("quat_to_matrix", "quaternions to matrices"),
    ("normalize", "normalise window"),
    ("tracker_features", "tracker features"),
    ("scene_crop", "scene crop"),
    ("known_frames", "known frames"),
    ("scene_encode", "scene encoder (misses, amortised)"),
    ("scene_cache", "scene cache lookup"),
    ("condition", "condition + PAE"),
    ("prior", "prior decoder"),
    ("denoiser", "denoiser"),
    ("diffusion_rest", "rest of diffusion loop"),
    ("fk", "FK"),
    ("align_arms", "arm alignment"),
    ("publish_rest", "rest of publishing"),
    ("commit", "commit"),
    ("worker_frame", "worker frame conversion"),
]
CONTAINERS = ["prepare_self", "sample_batch_self", "s2fusion_sample_self", "backend_run_self"]
OFFSET_STEP = 10  # demo frames between the starts of consecutive sessions' inputs
WARM_WINDOWS = 5  # untimed stride windows per level after the cold start
ROUND = 10  # batches a level runs before the next level's turn


class Recorder:
    """Exclusive (self) time per stage: a wrapped call's time less the wrapped calls inside it.
    Single-threaded, like the loop that drives it."""

    def __init__(self) -> None:
        self.self_ns: dict[str, int] = defaultdict(int)
        self.calls: dict[str, int] = defaultdict(int)
        # Per open wrapped call: its stage and its wrapped children's time so far.
        self._open: list[list[Any]] = []

    def wrap(self, stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._open.append([stage, 0])
            t0 = time.perf_counter_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                total = time.perf_counter_ns() - t0
                self.self_ns[stage] += total - self._open.pop()[1]
                # A call inside a call of its own stage (a runtime's net delegating to the
                # model's module) is one call of the stage.
                if not self._open or self._open[-1][0] != stage:
                    self.calls[stage] += 1
                if self._open:
                    self._open[-1][1] += total

        timed.profile_stage = stage  # type: ignore[attr-defined]
        return timed

    def take(self) -> tuple[dict[str, float], dict[str, int]]:
        """The ms and calls per stage since the last take, and a fresh start."""
        ms = {k: v / 1e6 for k, v in self.self_ns.items()}
        calls = dict(self.calls)
        self.self_ns.clear()
        self.calls.clear()
        return ms, calls


def instrument(rec: Recorder) -> tuple[list[str], list[str]]:
    """Wrap every target present; (wrapped "module:path", missing "module:path")."""
    for module_name in {m for m, _, _ in TARGETS}:  # all first: later imports see the originals
        with contextlib.suppress(ImportError):  # its targets are then listed missing
            importlib.import_module(module_name)
    found, missing = [], []
    for module_name, path, stage in TARGETS:
        owner: Any = sys.modules.get(module_name)
        *parents, attr = path.split(".")
        for p in parents:
            owner = getattr(owner, p, None)
        fn = None
        if owner is not None:
            fn = owner.__dict__.get(attr) if isinstance(owner, type) else getattr(owner, attr, None)
        if fn is None or not callable(fn):
            missing.append(f"{module_name}:{path}")
            continue
        if not hasattr(fn, "profile_stage"):
            setattr(owner, attr, rec.wrap(stage, fn))
        found.append(f"{module_name}:{path}")
    return found, missing


def instrument_nets(rec: Recorder, nets: object | None) -> list[str]:
    """Wrap the runtime's network calls on its nets object (None: the model's own modules)."""
    if nets is None:
        return []
    found = []
    for method, stage in NETS_METHODS.items():
        fn = getattr(nets, method, None)
        if callable(fn):
            setattr(nets, method, rec.wrap(stage, fn))
            found.append(f"nets.{method}")
    return found


# --- inputs and model -------------------------------------------------------------------------


def demo_frames() -> tuple[np.ndarray, np.ndarray]:
    from replay.reader import read_recording

    rec = read_recording(REPO / "assets" / "demo.mcap")
    pos = np.stack([f.positions for f in rec.frames]).astype(np.float32)
    quat = np.stack([f.orientations for f in rec.frames]).astype(np.float32)
    return pos, quat


def load_model(checkpoint: Path | None) -> tuple[Any, str]:
    """The checkpoint's model, else (no file at the default path) the realtime config with
    random weights; and how it was chosen."""
    from model.checkpoint import load_checkpoint
    from service.models import untrained_model

    path = checkpoint or REPO / "checkpoints" / "s2fusion.pt"
    if path.is_file():
        model, _ = load_checkpoint(path)
        return model, str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)
    if checkpoint is not None:
        raise SystemExit(f"--checkpoint: no file at {checkpoint}")
    return untrained_model("realtime").model, "untrained:realtime (no checkpoints/s2fusion.pt)"


def make_backend(model: Any, runtime: str, threads: int) -> tuple[Any, object | None]:
    """The service's in-process backend under `runtime`, warmed up; and its nets (None: torch)."""
    from service.backend import InProcessBackend

    if runtime != "torch":
        try:
            runtimes = importlib.import_module("model.runtime").RUNTIMES
        except ImportError as exc:
            raise SystemExit(f"--runtime {runtime}: no model runtimes here ({exc})") from exc
        if runtime not in runtimes:
            raise SystemExit(f"--runtime {runtime}: unknown; this tree has {', '.join(runtimes)}")
        if "nets" not in inspect.signature(model.sample).parameters:
            raise SystemExit(f"--runtime {runtime}: this tree's model.sample takes no nets")
    backend = InProcessBackend(runtime=runtime, threads=threads)
    try:
        backend.warm_up(model)
    except Exception as exc:
        raise SystemExit(f"--runtime {runtime}: the backend failed to build it: {exc}") from exc
    # The nets the backend built for this model (its own, so the wrapped calls are the ones run).
    return backend, backend._nets.get(id(model))


def load_scene() -> Any:
    from service.scenes import SceneStore

    store = SceneStore(Path(tempfile.mkdtemp(prefix="s2-profile-")), n_points=100_000)
    store.builtin()
    return store.resolve("simple_room").scene


# --- one level: B sessions, batched ------------------------------------------------------------


@dataclass
class Session:
    sampler: Any  # model.sampler.StreamingSampler
    job: Any  # service.worker.ModelJob
    offset: int
    t: int = 0  # frames handed in so far

    def add(self, pos: np.ndarray, quat: np.ndarray) -> None:
        from service.worker import _Meta

        i = (self.offset + self.t) % len(pos)
        now = time.monotonic_ns()
        self.job.meta.append(_Meta(now, now, 0, None))
        self.sampler.add(pos[i], quat[i], now)
        self.t += 1


@dataclass
class Batch:
    wall_ms: float
    cpu_ms: float  # this thread's CPU time: what other processes' load leaves out
    stages_ms: dict[str, float]
    calls: dict[str, int]
    hits: int
    misses: int


def run_batch(
    sessions: Sequence[Session], model: Any, backend: Any, worker: Any, frames: Any, stride: int
) -> tuple[float, float]:
    """One backend call over every session's window, as the service's worker runs it: the new
    frames in, prepare, run, commit, frame conversion. Returns (wall ms, CPU ms)."""
    t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
    for s in sessions:
        for _ in range(stride):
            s.add(*frames)
    t_start = time.monotonic_ns()
    requests = [s.sampler.prepare() for s in sessions]
    results = backend.run(model, requests)
    t_end = time.monotonic_ns()
    for s, request, result in zip(sessions, requests, results, strict=True):
        poses = s.sampler.commit(request, result)
        for p in poses:
            worker._frame(s.job, p, t_start, t_end, len(poses))
    return (time.perf_counter_ns() - t0) / 1e6, (time.thread_time_ns() - c0) / 1e6


def make_sessions(model: Any, scene: Any, b: int, args: argparse.Namespace) -> list[Session]:
    from model.sampler import StreamingSampler
    from service.worker import ModelJob

    out = []
    for i in range(b):
        sampler = StreamingSampler(
            model, scene, seed=i, stride=args.stride, guidance=args.guidance, steps=args.steps
        )
        make = functools.partial(_same, sampler)
        job = ModelJob(make_sampler=make, deliver=lambda f: None, on_error=print)
        out.append(Session(sampler, job, offset=i * OFFSET_STEP))
    return out


def _same(sampler: Any) -> Any:
    return sampler


def cold_start(sessions: Sequence[Session], model: Any, backend: Any, frames: Any) -> None:
    """Fill every session's ring (one cold-start window publishing all but the newest frame) and
    commit it: the timed windows then run on full windows of real frames, with known frames."""
    for s in sessions:
        for _ in range(model.cfg.window - 1):
            s.add(*frames)
    requests = [s.sampler.prepare() for s in sessions]
    for s, request, result in zip(sessions, requests, backend.run(model, requests), strict=True):
        s.sampler.commit(request, result)
        s.job.meta.clear()


@dataclass
class Level:
    """B sessions batched together, and their timed batches."""

    b: int
    sessions: list[Session]
    worker: Any  # service.worker.ModelWorker (its frame conversion only; not started)
    batches: list[Batch]
    done: int = 0  # batches run, warm-up included


def start_level(
    b: int, model: Any, scene: Any, backend: Any, frames: Any, args: argparse.Namespace
) -> Level:
    from service.worker import ModelWorker

    sessions = make_sessions(model, scene, b, args)
    cold_start(sessions, model, backend, frames)
    return Level(b, sessions, ModelWorker(backend), [])


def run_rounds(
    levels: Sequence[Level], model: Any, backend: Any, rec: Recorder, frames: Any, args: Any
) -> None:
    """Every level's batches, a few at a time in turn, so that a change in the machine's load
    falls on every level alike."""
    total = WARM_WINDOWS + args.windows
    while any(lv.done < total for lv in levels):
        for lv in levels:
            for _ in range(min(ROUND, total - lv.done)):
                rec.take()
                h0, m0 = backend.scenes.hits, backend.scenes.misses
                wall, cpu = run_batch(lv.sessions, model, backend, lv.worker, frames, args.stride)
                ms, calls = rec.take()
                if lv.done >= WARM_WINDOWS:
                    hits, misses = backend.scenes.hits - h0, backend.scenes.misses - m0
                    lv.batches.append(Batch(wall, cpu, ms, calls, hits, misses))
                lv.done += 1


# --- statistics --------------------------------------------------------------------------------


def _stats(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {
        "median": round(float(np.median(a)), 3),
        "p90": round(float(np.percentile(a, 90)), 3),
        "mean": round(float(a.mean()), 3),
    }


def summarise(b: int, batches: Sequence[Batch]) -> dict[str, Any]:
    """Per-window figures of one level: every batch's time divided by its B windows."""
    leaves = [k for k, _ in LEAVES]
    stages = {k: _stats([x.stages_ms.get(k, 0.0) / b for x in batches]) for k in leaves}
    overhead = [(x.wall_ms - sum(x.stages_ms.get(k, 0.0) for k in leaves)) / b for x in batches]
    stages["python_overhead"] = _stats(overhead)
    n = len(batches)
    calls = {
        k: round(sum(x.calls.get(k, 0) for x in batches) / (n * b), 2) for k in leaves + CONTAINERS
    }
    return {
        "batch": b,
        "batches_timed": n,
        "window_ms": _stats([x.wall_ms / b for x in batches]),
        "window_cpu_ms": _stats([x.cpu_ms / b for x in batches]),
        "batch_ms": _stats([x.wall_ms for x in batches]),
        "stages_ms_per_window": stages,
        "overhead_parts_ms_per_window": {
            k: _stats([x.stages_ms.get(k, 0.0) / b for x in batches]) for k in CONTAINERS
        },
        "calls_per_window": calls,
        "scene": scene_summary(b, batches),
    }


def scene_summary(b: int, batches: Sequence[Batch]) -> dict[str, Any]:
    """Hit rate; a hit's cost (the lookup, per window, in batches without a miss) and a miss's
    (the encoder, per crop encoded); the crop kept (per window, no miss) and chosen anew (per new
    crop: a miss is a window whose origin left its cell)."""
    hits = sum(x.hits for x in batches)
    misses = sum(x.misses for x in batches)
    calm = [x for x in batches if x.misses == 0]
    moved = [x for x in batches if x.misses]
    hit_ms = [x.stages_ms.get("scene_cache", 0.0) / b for x in calm]
    kept_ms = [x.stages_ms.get("scene_crop", 0.0) / b for x in calm]
    kept = float(np.median(kept_ms)) if kept_ms else 0.0
    new_ms = [
        (x.stages_ms.get("scene_crop", 0.0) - (b - x.misses) * kept) / x.misses for x in moved
    ]
    miss_ms = [x.stages_ms.get("scene_encode", 0.0) / x.misses for x in moved]
    return {
        "hits": hits,
        "misses": misses,
        "hit_rate": round(hits / max(hits + misses, 1), 3),
        "hit_ms": _stats(hit_ms) if hit_ms else None,
        "miss_encode_ms_per_crop": _stats(miss_ms) if miss_ms else None,
        "crop_kept_ms": _stats(kept_ms) if kept_ms else None,
        "crop_new_ms_per_crop": _stats(new_ms) if new_ms else None,
    }


def markdown(levels: Sequence[dict[str, Any]]) -> str:
    """Rows: stages; columns: B; cells: mean ms per window (the rows add up to the mean wall)."""
    head = "| stage | " + " | ".join(f"B={lv['batch']}" for lv in levels) + " |"
    rule = "|---|" + "---:|" * len(levels)
    rows = [head, rule]
    labels = [*LEAVES, ("python_overhead", "Python overhead")]
    for key, label in labels:
        cells = [f"{lv['stages_ms_per_window'][key]['mean']:.2f}" for lv in levels]
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    walls = (("mean", "mean"), ("median", "median"), ("p90", "p90"))
    for what, key in walls:
        cells = [f"**{lv['window_ms'][key]:.2f}**" for lv in levels]
        rows.append(f"| **window wall ({what})** | " + " | ".join(cells) + " |")
    cpu = [f"{lv['window_cpu_ms']['median']:.2f}" for lv in levels]
    rows.append("| window CPU time (median) | " + " | ".join(cpu) + " |")
    batch = [f"{lv['batch_ms']['median']:.2f}" for lv in levels]
    rows.append("| batch wall (median, ms per batch) | " + " | ".join(batch) + " |")
    hit_rate = [f"{lv['scene']['hit_rate']:.0%}" for lv in levels]
    rows.append("| scene cache hit rate | " + " | ".join(hit_rate) + " |")
    return "\n".join(rows)


# --- entry point -------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--windows", type=int, default=100, help="timed windows per session and level")
    p.add_argument("--batches", default="1,2,4,8", help="sessions per batch, comma separated")
    p.add_argument("--threads", type=int, default=1, help="torch (and runtime) threads")
    p.add_argument("--runtime", default="torch", help="InProcessBackend runtime (model.runtime)")
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--steps", type=int, default=1)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--guidance", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="write the JSON here (else stdout)")
    args = p.parse_args(argv)
    try:
        args.batch_sizes = [int(x) for x in args.batches.split(",") if x.strip()]
    except ValueError:
        p.error(f"--batches: comma-separated integers, got {args.batches!r}")
    if not args.batch_sizes or min(args.batch_sizes) < 1:
        p.error("--batches: at least one batch size, each >= 1")
    for name in ("windows", "threads", "steps", "stride"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    t_run = time.perf_counter()
    rec = Recorder()
    found, missing = instrument(rec)
    model, model_name = load_model(args.checkpoint)
    if not 1 <= args.stride < model.cfg.window:
        raise SystemExit(f"--stride must be in [1, {model.cfg.window - 1}]")
    backend, nets = make_backend(model, args.runtime, args.threads)
    found += instrument_nets(rec, nets)
    scene = load_scene() if model.uses_scene else None
    frames = demo_frames()
    runs = [start_level(b, model, scene, backend, frames, args) for b in args.batch_sizes]
    run_rounds(runs, model, backend, rec, frames, args)
    levels = [summarise(lv.b, lv.batches) for lv in runs]
    result = {
        "bench": "window_profile",
        "command": " ".join(["bench/window_profile.py", *(argv or sys.argv[1:])]),
        "model": model_name,
        "runtime": args.runtime,
        "stride": args.stride,
        "steps": args.steps,
        "guidance": args.guidance,
        "threads": args.threads,
        "scene": "simple_room (100000 points)" if scene is not None else None,
        "windows_per_session": args.windows,
        "cpu_count": os.cpu_count(),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "run_s": round(time.perf_counter() - t_run, 1),
        "source": str(Path(sys.modules["model.sampler"].__file__ or "").parent.parent),
        "wrapped": found,
        "stages_missing": missing,
        "levels": levels,
    }
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    else:
        print(text)
    print(markdown(levels), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
