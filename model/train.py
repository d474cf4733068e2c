"""The training loop: one part at a time (pae → prior → denoiser, and the regression baseline),
AdamW, progress lines, periodic validation and checkpoints, resumable from `out`.

Files in `out`: `s2fusion.pt` / `baseline.pt` (checkpoints via `model.checkpoint`, loadable with
no flags); `s2fusion.state.pt` / `baseline.state.pt` (per part: steps done and optimizer state,
plus the finished parts, so `resume` continues a part exactly or trains a finished one further);
`history.jsonl` (one JSON object per logged train/val point: part, step, split, loss, the part's
loss terms, unix time — the model card's curves). Each step draws its batch and its torch
randomness from (seed, part, step), so a resumed run continues the same sequence.
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch

from model.baseline import Baseline
from model.batch import Batch
from model.checkpoint import load_checkpoint, save_checkpoint
from model.config import S2FusionConfig
from model.dataset import WindowDataset
from model.s2fusion import S2Fusion
from model.warm_start import denoiser_from_baseline

Part = Literal["pae", "prior", "denoiser", "baseline"]
PartArg = Literal["pae", "prior", "denoiser", "baseline", "all"]
PARTS: tuple[Part, ...] = ("pae", "prior", "denoiser", "baseline")
S2_PARTS: tuple[Part, ...] = ("pae", "prior", "denoiser")  # training order: each uses the last
Model = S2Fusion | Baseline
Log = Callable[[str], None]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class TrainResult:
    checkpoints: dict[str, Path] = field(default_factory=dict)  # "s2fusion" / "baseline" → path
    steps: dict[str, int] = field(default_factory=dict)  # part → steps trained in total
    last_loss: dict[str, float] = field(default_factory=dict)
    last_val: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class LoopSettings:
    """How often to log (steps), validate and checkpoint; val_batches fixed validation batches."""

    log_every: int = 20
    val_every: int = 200
    val_batches: int = 4
    ckpt_every: int = 500
    warmup: int = 100
    snapshot_every: int = 0  # >0: also keep the weights every this many steps in out/snapshots
    data_threads: int = 0  # >0: build the next batches in background threads (GPU training)


class Draw(NamedTuple):
    """How a part's batches are drawn: with scene crops, with the vertical world offset, with
    this fraction of cold-start windows (training batches only)."""

    scene: bool
    offset: bool
    cold_start: float = 0.0


def parts_of(part: PartArg) -> tuple[Part, ...]:
    if part == "all":
        return PARTS
    if part not in PARTS:
        raise ValueError(f"unknown part {part!r}; expected one of {[*PARTS, 'all']}")
    return (part,)


def train(
    part: PartArg,
    data: WindowDataset,
    config: S2FusionConfig,
    out: str | Path,
    *,
    resume: bool = False,
    seed: int = 0,
    device: str = "cpu",
    steps: int | None = None,
    batch_size: int | None = None,
    loop: LoopSettings = LoopSettings(),
    log: Log = _stderr,
    init_from: str | Path | None = None,
    init_parts: Sequence[Part] = ("pae", "prior"),
    denoiser_from: str | Path | None = None,
) -> TrainResult:
    """Train `part` ("all": pae, prior, denoiser, then the baseline) and write checkpoints to out.

    steps: per part (default: the config's `train.steps_<part>`); resume: continue from the
    checkpoint and state in `out` (its config wins over `config`); without it an existing
    checkpoint in `out` is an error rather than silently overwritten. init_from: a fresh S²Fusion
    starts with `init_parts` (and the feature statistics) copied from this checkpoint and counted
    as trained — an ablation that changes only the denoiser reuses the full model's PAE and prior.
    denoiser_from: a baseline checkpoint whose transformer a denoiser that has not yet trained
    starts from (`model.warm_start`).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available")
    parts = parts_of(part)
    kinds = {_kind(p) for p in parts}
    if not resume:
        for kind in sorted(kinds):
            if (out / f"{kind}.pt").is_file():
                raise ValueError(
                    f"{out / (kind + '.pt')} exists: pass resume (--resume) or choose another "
                    "output folder"
                )
    result = TrainResult()
    history = out / "history.jsonl"
    for p in parts:
        kind = _kind(p)
        model, state = _open(kind, out, config, data, seed, log)
        if init_from is not None and kind == "s2fusion" and not state["done"]:
            _init_parts(model, state, Path(init_from), init_parts, log)
        if denoiser_from is not None and p == "denoiser" and _fresh(state, p):
            _warm_start(model, state, Path(denoiser_from), log)
        if p == "denoiser" and "pae" not in state["done"] and model.cfg.use_pae:
            log("[denoiser] warning: the PAE is untrained; train 'pae' first (or 'all')")
        total = steps if steps is not None else _config_steps(model.cfg, p)
        _train_part(
            p, model, state, data, out, history, total, batch_size, seed, dev, loop, log, result
        )
        result.checkpoints[kind] = out / f"{kind}.pt"
    return result


def _kind(part: Part) -> str:
    return "baseline" if part == "baseline" else "s2fusion"


def _config_steps(cfg: S2FusionConfig, part: Part) -> int:
    return int(getattr(cfg.train, f"steps_{part}"))


def _open(
    kind: str,
    out: Path,
    config: S2FusionConfig,
    data: WindowDataset,
    seed: int,
    log: Log,
) -> tuple[Model, dict]:
    """The model and its training state: from `out` when it has a checkpoint, else fresh."""
    ckpt, state_path = out / f"{kind}.pt", out / f"{kind}.state.pt"
    if ckpt.is_file():
        model, meta = load_checkpoint(ckpt)
        if model.cfg.to_dict() != config.to_dict():
            log(f"[{kind}] resuming with the checkpoint's config {model.cfg.name!r}")
        state = torch.load(state_path, weights_only=True) if state_path.is_file() else None
        if state is None:  # a shipped or copied checkpoint without state: parts recorded in meta
            done = list(meta.get("meta", {}).get("done", []))
            state = {
                "done": done,
                "steps": dict(meta.get("meta", {}).get("steps", {})),
                "optim": {},
            }
        log(f"[{kind}] resumed from {ckpt} (done: {state['done'] or 'nothing'})")
        return model, state
    torch.manual_seed(seed)  # seeded initialisation
    model = Baseline(config) if kind == "baseline" else S2Fusion(config)
    mean, std = data.feature_stats(np.random.default_rng((seed, 7)))
    model.set_feature_stats(mean, std)
    if isinstance(model, S2Fusion) and config.diffusion.standardize:
        model.set_motion_stats(*data.motion_stats(np.random.default_rng((seed, 8))))
    return model, {"done": [], "steps": {}, "optim": {}}


def _parameters(model: Model, part: Part) -> list[torch.nn.Parameter]:
    if isinstance(model, Baseline):
        return list(model.parameters())
    if part == "baseline":
        raise ValueError("part 'baseline' trains a Baseline model, not S2Fusion")
    return model.part_parameters(part)


def _loss(model: Model, part: Part, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
    if isinstance(model, Baseline):
        return model.loss(batch)
    if part == "baseline":
        raise ValueError("part 'baseline' trains a Baseline model, not S2Fusion")
    return model.loss(part, batch)


def _train_part(
    part: Part,
    model: Model,
    state: dict,
    data: WindowDataset,
    out: Path,
    history: Path,
    total: int,
    batch_size: int | None,
    seed: int,
    dev: torch.device,
    loop: LoopSettings,
    log: Log,
    result: TrainResult,
) -> None:
    cfg = model.cfg
    bs = batch_size or cfg.train.batch_size
    model.to(dev)
    params = _parameters(model, part)
    opt = torch.optim.AdamW(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    start = int(state["steps"].get(part, 0))  # interrupted, or finished and trained further
    if part in state["optim"]:
        opt.load_state_dict(state["optim"][part])
    if start >= total:
        log(f"[{part}] already trained ({start} >= {total} steps); skipping")
        result.steps[part] = start
        return
    if start:
        log(f"[{part}] resuming at step {start}/{total}")
    scene = part == "denoiser" and cfg.use_scene
    # The denoiser always sees the vertical world offset, with or without a scene (ablation).
    draw = Draw(scene=scene, offset=part == "denoiser", cold_start=cfg.train.cold_start)
    pid = PARTS.index(part)
    val = _val_batches(data, bs, seed, pid, draw, loop.val_batches, log, part)
    warm = max(1, loop.warmup)  # independent of total, so a resumed run keeps the same schedule
    t0, last = time.monotonic(), start
    step = start
    batches = _batches(data, bs, seed, pid, draw, range(start + 1, total + 1), loop.data_threads)
    for step, batch in zip(range(start + 1, total + 1), batches, strict=True):
        torch.manual_seed(seed * 10_000_019 + pid * 1_000_003 + step)
        model.train()
        for g in opt.param_groups:
            g["lr"] = cfg.train.lr * lr_factor(step, total, warm, cfg.train.cooldown)
        loss, logs = _loss(model, part, batch.to(dev))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        opt.step()
        result.last_loss[part] = float(loss.detach())
        if step % loop.log_every == 0 or step == total:
            rate = (step - last) / max(time.monotonic() - t0, 1e-9)
            terms = " ".join(f"{k} {v:.4g}" for k, v in logs.items())
            eta = (total - step) / max(rate, 1e-9)
            log(
                f"[{part}] step {step}/{total} loss {result.last_loss[part]:.4g} ({terms}) "
                f"{rate:.2f} steps/s ETA {_hms(eta)}"
            )
            _append(history, part, step, "train", result.last_loss[part], logs)
        if val and (step % loop.val_every == 0 or step == total):
            v = _validate(model, part, val, dev, seed)
            result.last_val[part] = v
            log(f"[{part}] step {step}/{total} val loss {v:.4g}")
            _append(history, part, step, "val", v, {})
        if step % loop.ckpt_every == 0 and step < total:
            state["steps"][part] = step
            state["optim"][part] = opt.state_dict()
            _save(model, state, data, out)
        if loop.snapshot_every > 0 and step % loop.snapshot_every == 0:
            _snapshot(model, state, data, out, part, step)
    state["done"] = sorted({*state["done"], part}, key=PARTS.index)
    state["steps"][part] = step
    state["optim"][part] = opt.state_dict()
    _save(model, state, data, out)
    result.steps[part] = step
    log(f"[{part}] done: {step} steps; checkpoint {out / (model.kind + '.pt')}")


def lr_factor(step: int, total: int, warmup: int, cooldown: int) -> float:
    """The learning rate's multiplier at `step` (1-based) of a `total`-step run: linear warm-up
    over `warmup` steps, then 1, then (cooldown > 0) linear decay over the last `cooldown` steps
    to 1 / cooldown at the final step."""
    factor = min(1.0, step / max(1, warmup))
    if cooldown > 0:
        factor *= min(1.0, (total - step + 1) / cooldown)
    return factor


def _batches(
    data: WindowDataset,
    bs: int,
    seed: int,
    pid: int,
    draw: Draw,
    steps: range,
    threads: int,
) -> Iterator[Batch]:
    """The training batch of each step, from its own (seed, part, step) generator, so the
    sequence is the same inline or prefetched by `threads` background threads."""

    def make(step: int) -> Batch:
        rng = np.random.default_rng((seed, pid, step))
        return data.sample(
            "train", bs, rng, scene=draw.scene, offset=draw.offset, cold_start=draw.cold_start
        )

    if threads <= 0:
        yield from (make(s) for s in steps)
        return
    with ThreadPoolExecutor(max_workers=threads) as pool:
        ahead: deque[Future[Batch]] = deque()
        it = iter(steps)
        for s in itertools.islice(it, 2 * threads):
            ahead.append(pool.submit(make, s))
        while ahead:
            batch = ahead.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                ahead.append(pool.submit(make, nxt))
            yield batch


def _val_batches(
    data: WindowDataset,
    bs: int,
    seed: int,
    pid: int,
    draw: Draw,
    n: int,
    log: Log,
    part: str,
) -> list[Batch]:
    if len(data.val) == 0 or n <= 0:
        log(f"[{part}] no validation windows: validation skipped")
        return []
    rng = np.random.default_rng((seed, pid, 10**9))
    return [data.sample("val", bs, rng, scene=draw.scene, offset=draw.offset) for _ in range(n)]


def _validate(
    model: Model, part: Part, batches: list[Batch], dev: torch.device, seed: int
) -> float:
    model.eval()
    total = 0.0
    with torch.no_grad(), torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(seed)  # the same diffusion timesteps at every validation
        for b in batches:
            total += float(_loss(model, part, b.to(dev))[0])
    return total / len(batches)


def _init_parts(model: Model, state: dict, source: Path, parts: Sequence[Part], log: Log) -> None:
    """Copy `parts`' weights and the feature statistics from the checkpoint `source`."""
    if not isinstance(model, S2Fusion):
        raise ValueError("init_from applies to the S²Fusion model only")
    src, meta = load_checkpoint(source)
    if not isinstance(src, S2Fusion):
        raise ValueError(f"{source}: not an S²Fusion checkpoint (kind {meta.get('kind')!r})")
    for part in parts:
        mine, theirs = getattr(model, part).state_dict(), getattr(src, part).state_dict()
        bad = [k for k in mine if k not in theirs or theirs[k].shape != mine[k].shape]
        if bad:
            raise ValueError(
                f"{source}: part {part!r} does not fit this config (e.g. {bad[0]!r}); "
                "it must have been trained with the same sizes and conditioning"
            )
        getattr(model, part).load_state_dict(theirs)
        state["done"].append(part)
        state["steps"][part] = int(meta.get("meta", {}).get("steps", {}).get(part, 0))
    model.set_feature_stats(src.feat_mean.clone(), src.feat_std.clone())
    state["init_from"] = {"file": str(source), "sha256": meta.get("sha256"), "parts": list(parts)}
    log(f"[s2fusion] {', '.join(parts)} and feature statistics copied from {source}")


def _fresh(state: dict, part: Part) -> bool:
    """True while `part` has taken no step (a resumed run keeps the weights it has)."""
    return int(state["steps"].get(part, 0)) == 0 and part not in state["optim"]


def _warm_start(model: Model, state: dict, source: Path, log: Log) -> None:
    """The denoiser from the baseline checkpoint `source`'s transformer."""
    if not isinstance(model, S2Fusion):
        raise ValueError("denoiser_from applies to the S²Fusion model only")
    base, meta = load_checkpoint(source)
    if not isinstance(base, Baseline):
        raise ValueError(f"{source}: not a baseline checkpoint (kind {meta.get('kind')!r})")
    denoiser_from_baseline(model, base)
    steps = int(meta.get("meta", {}).get("steps", {}).get("baseline", 0))
    state["denoiser_from"] = {"file": str(source), "sha256": meta.get("sha256"), "steps": steps}
    log(f"[denoiser] starts from the baseline's transformer ({source}, {steps} steps)")


def _save(model: Model, state: dict, data: WindowDataset, out: Path) -> None:
    extra = {k: state[k] for k in ("init_from", "denoiser_from") if k in state}
    _write_weights(out / f"{model.kind}.pt", model, state, data, dict(state["steps"]), extra)
    # Temp file then rename, like the checkpoint: a kill mid-write must not truncate the state.
    state_path = out / f"{model.kind}.state.pt"
    tmp = state_path.with_name(state_path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(state_path)


def _snapshot(
    model: Model, state: dict, data: WindowDataset, out: Path, part: Part, step: int
) -> None:
    """The weights at `step` as out/snapshots/<kind>-<part>-<step>.pt (for weight averaging or
    picking a step); the training state is not kept with them."""
    (out / "snapshots").mkdir(exist_ok=True)
    path = out / "snapshots" / f"{model.kind}-{part}-{step}.pt"
    _write_weights(path, model, state, data, {**state["steps"], part: step}, {"snapshot": True})


def _write_weights(
    path: Path, model: Model, state: dict, data: WindowDataset, steps: dict, extra: dict
) -> None:
    meta = {"done": list(state["done"]), "steps": steps, **extra}
    save_checkpoint(path, model, data=data.describe(), meta=meta)


def _append(path: Path, part: str, step: int, split: str, loss: float, logs: dict) -> None:
    row = {"part": part, "step": step, "split": split, "loss": loss, **logs, "time": time.time()}
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
