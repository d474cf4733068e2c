"""The training loop: one part at a time (pae → prior → denoiser, and the regression baseline),
AdamW, progress lines, periodic validation and checkpoints, resumable from `out`.

Files in `out`: `s2fusion.pt` / `baseline.pt` (checkpoints via `model.checkpoint`, loadable with
no flags); `s2fusion.state.pt` / `baseline.state.pt` (per part: steps done and optimizer state,
plus the finished parts, so `resume` continues a part exactly or trains a finished one further);
`history.jsonl` (one JSON object per logged train/val point: part, step, split, loss, the part's
loss terms, unix time — the model card's curves). Each step draws its batch and its torch
randomness from (seed, part, step), so a resumed run continues the same sequence.

Fine-tuning: `init_from` copies trained parts (or a whole baseline) into a fresh run; a copied
part keeps its step count S, and a call that names it takes `steps` more (S + steps in all),
with a fresh optimizer and the warm-up and cool-down counted from its first step ("all" keeps
copied parts as they are).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import sys
import time
from collections import deque
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from model.augment import Augmentation
from model.baseline import Baseline
from model.batch import Batch
from model.batch_pool import nbytes, prefetched
from model.checkpoint import load_checkpoint, run_config, save_checkpoint
from model.config import RunConfig, TrainConfig, with_overrides
from model.dataset import WindowDataset
from model.s2fusion import S2Fusion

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
    stopped: list[str] = field(default_factory=list)  # parts the time budget (stop_at) cut short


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
    data_workers: int = 0  # >0: build them in this many forked processes instead (GPU training)
    bf16: bool = False  # the training step's forward and loss under bfloat16 autocast
    # time.monotonic() by which a call must have stopped: a part that would step past it
    # checkpoints and stops (resume continues it); later parts are not started.
    stop_at: float | None = None

    def __post_init__(self) -> None:
        if self.data_threads > 0 and self.data_workers > 0:
            raise ValueError("give data_threads or data_workers, not both")


class Draw(NamedTuple):
    """How a part's batches are drawn: with scene crops, with the vertical world offset, with
    this fraction of cold-start windows and these augmentations (both training batches only)."""

    scene: bool
    offset: bool
    cold_start: float = 0.0
    augmentation: Augmentation | None = None


@dataclass
class TrainState:
    """A run's progress, saved beside its checkpoint (`<kind>.state.pt`) so that `resume`
    continues it: the finished parts, the steps each has taken, each part's optimizer state, and
    the checkpoint a fine-tuning run was copied from (its parts' base steps)."""

    done: list[str] = field(default_factory=list)
    steps: dict[str, int] = field(default_factory=dict)
    optim: dict[str, dict[str, Any]] = field(default_factory=dict)
    init_from: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain containers only: the file is read back with `weights_only=True`."""
        out: dict[str, Any] = {"done": self.done, "steps": self.steps, "optim": self.optim}
        if self.init_from is not None:
            out["init_from"] = self.init_from
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainState:
        """A saved state; older runs' `denoiser_from` record (a removed warm start) is dropped:
        its effect is in the weights already."""
        return cls(
            done=list(data.get("done", [])),
            steps={k: int(v) for k, v in data.get("steps", {}).items()},
            optim=dict(data.get("optim", {})),
            init_from=data.get("init_from"),
        )

    def base(self, part: str) -> int:
        """The steps a part copied by init_from already had (0 for a part trained here)."""
        return int((self.init_from or {}).get("steps", {}).get(part, 0))


def parts_of(part: PartArg) -> tuple[Part, ...]:
    if part == "all":
        return PARTS
    if part not in PARTS:
        raise ValueError(f"unknown part {part!r}; expected one of {[*PARTS, 'all']}")
    return (part,)


def train(
    part: PartArg,
    data: WindowDataset,
    config: RunConfig,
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
    overrides: Sequence[str] = (),
) -> TrainResult:
    """Train `part` ("all": pae, prior, denoiser, then the baseline) and write checkpoints to out.

    config: the run's model, sampler (the checkpoint's sampling defaults; the denoiser's
    prior-input windows are drawn as it samples) and train sections.
    steps: per part (default: the config's `train.steps_<part>`); resume: continue from the
    checkpoint and state in `out` (its config wins over `config`); without it an existing
    checkpoint in `out` is an error rather than silently overwritten. init_from: a fresh S²Fusion
    starts with `init_parts` (and the feature statistics) copied from this checkpoint and counted
    as trained — an ablation that changes only the denoiser reuses the full model's PAE and prior;
    a fresh baseline starts as a copy of a baseline checkpoint. A copied part that this call
    names is fine-tuned: `steps` more than the source gave it, with a fresh optimizer ("all"
    keeps copied parts as they are). overrides: `KEY=VALUE` settings of the train and sampler
    sections that a resumed run takes on over its checkpoint's config (how a staged recipe
    changes the training between calls); a fresh run has them in `config` already.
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
        if loop.stop_at is not None and time.monotonic() >= loop.stop_at:
            log(f"[{p}] time budget spent: not started")
            result.stopped.append(p)
            break
        kind = _kind(p)
        model, run, state = _open(kind, out, config, data, seed, log, overrides)
        if init_from is not None and not state.done:
            _init_from(model, state, Path(init_from), init_parts, part, log)
        if p == "denoiser" and "pae" not in state.done and model.cfg.use_pae:
            log("[denoiser] warning: the PAE is untrained; train 'pae' first (or 'all')")
        if part == "all" and state.base(p):
            # "all" keeps copied parts as they are (an ablation reuses them); naming one
            # fine-tunes it.
            log(f"[{p}] copied by init_from: kept as is under 'all' (name it to fine-tune it)")
            _save(model, run.train, state, data, out)
            result.steps[p] = int(state.steps[p])
            result.checkpoints[kind] = out / f"{kind}.pt"
            continue
        total = state.base(p) + (steps if steps is not None else _config_steps(run.train, p))
        _train_part(
            p, model, run.train, state, data, out, history, total, batch_size, seed, dev, loop,
            log, result,
        )  # fmt: skip
        result.checkpoints[kind] = out / f"{kind}.pt"
        if result.stopped:
            break
    return result


def _kind(part: Part) -> str:
    return "baseline" if part == "baseline" else "s2fusion"


def _config_steps(tc: TrainConfig, part: Part) -> int:
    return int(getattr(tc, f"steps_{part}"))


def _open(
    kind: str,
    out: Path,
    config: RunConfig,
    data: WindowDataset,
    seed: int,
    log: Log,
    overrides: Sequence[str] = (),
) -> tuple[Model, RunConfig, TrainState]:
    """The model, its run config and its training state: from `out` when it has a checkpoint
    (whose config wins, with the train and sampler `overrides` over it), else fresh."""
    ckpt, state_path = out / f"{kind}.pt", out / f"{kind}.state.pt"
    if ckpt.is_file():
        model, meta = load_checkpoint(ckpt)
        run = resumed_config(run_config(meta), overrides)
        model.sampling = run.sampler
        if run.to_dict() != config.to_dict():
            log(f"[{kind}] resuming with the checkpoint's config {run.name!r}")
        if state_path.is_file():
            state = TrainState.from_dict(torch.load(state_path, weights_only=True))
        else:  # a shipped or copied checkpoint without state: parts recorded in meta
            # (a fine-tuning run's base steps among them: its steps stay counted from them)
            state = TrainState.from_dict({**meta.get("meta", {}), "optim": {}})
        log(f"[{kind}] resumed from {ckpt} (done: {state.done or 'nothing'})")
        return model, run, state
    torch.manual_seed(seed)  # seeded initialisation
    cls = Baseline if kind == "baseline" else S2Fusion
    fresh: Model = cls(config.model, config.sampler)
    mean, std = data.feature_stats(np.random.default_rng((seed, 7)))
    fresh.set_feature_stats(mean, std)
    return fresh, config, TrainState()


def resumed_config(run: RunConfig, overrides: Sequence[str]) -> RunConfig:
    """A resumed run's config with `overrides` over it; only the train and sampler sections
    may change (the weights fix the architecture)."""
    new = with_overrides(run, list(overrides))
    if new.model != run.model:
        raise ValueError(
            "a resumed run keeps its architecture: only train.* and sampler.* settings may "
            "change (start a fresh run, or --init-from this checkpoint, to change the model)"
        )
    return new


def _parameters(model: Model, part: Part) -> list[torch.nn.Parameter]:
    if isinstance(model, Baseline):
        return list(model.parameters())
    if part == "baseline":
        raise ValueError("part 'baseline' trains a Baseline model, not S2Fusion")
    return model.part_parameters(part)


def _loss(
    model: Model, part: Part, batch: Batch, tc: TrainConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    if isinstance(model, Baseline):
        return model.loss(batch, tc)
    if part == "baseline":
        raise ValueError("part 'baseline' trains a Baseline model, not S2Fusion")
    return model.loss(part, batch, tc)


def _train_part(
    part: Part,
    model: Model,
    tc: TrainConfig,
    state: TrainState,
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
    bs = batch_size or tc.batch_size
    model.to(dev)
    params = _parameters(model, part)
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    start = int(state.steps.get(part, 0))  # interrupted, or finished and trained further
    if part in state.optim:
        opt.load_state_dict(state.optim[part])
    if start >= total:
        log(f"[{part}] already trained ({start} >= {total} steps); skipping")
        result.steps[part] = start
        return
    if start:
        log(f"[{part}] resuming at step {start}/{total}")
    scene = part == "denoiser" and model.cfg.use_scene
    # The denoiser always sees the vertical world offset, with or without a scene (ablation).
    aug = Augmentation.from_train(tc)
    draw = Draw(
        scene=scene,
        offset=part == "denoiser",
        cold_start=tc.cold_start,
        augmentation=aug if aug.active else None,
    )
    pid = PARTS.index(part)
    val = _val_batches(data, bs, seed, pid, draw, loop.val_batches, log, part)
    warm = max(1, loop.warmup)  # independent of total, so a resumed run keeps the same schedule
    base = state.base(part)
    if base and start == base:
        log(f"[{part}] fine-tuning from the copied {base} steps: {total - base} more")
    t0, last = time.monotonic(), start
    step = start
    longest = 0.0  # the slowest step so far (with its validation and checkpoint), for stop_at
    todo = range(start + 1, total + 1)
    size = nbytes(val[0]) if val else None  # how much shared memory prefetching needs
    with contextlib.closing(_batches(data, bs, seed, pid, draw, todo, loop, size)) as batches:
        for step in todo:
            if loop.stop_at is not None and time.monotonic() + longest > loop.stop_at:
                step -= 1  # not taken
                break
            began = time.monotonic()
            batch = next(batches)
            torch.manual_seed(seed * 10_000_019 + pid * 1_000_003 + step)
            model.train()
            for g in opt.param_groups:
                g["lr"] = tc.lr * lr_factor(step - base, total - base, warm, tc.cooldown)
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=loop.bf16):
                loss, logs = _loss(model, part, batch.to(dev), tc)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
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
                v = _validate(model, part, tc, val, dev, seed)
                result.last_val[part] = v
                log(f"[{part}] step {step}/{total} val loss {v:.4g}")
                _append(history, part, step, "val", v, {})
            if step % loop.ckpt_every == 0 and step < total:
                state.steps[part] = step
                state.optim[part] = opt.state_dict()
                _save(model, tc, state, data, out)
            if loop.snapshot_every > 0 and step % loop.snapshot_every == 0:
                _snapshot(model, tc, state, data, out, part, step)
            longest = max(longest, time.monotonic() - began)
    state.steps[part] = step
    state.optim[part] = opt.state_dict()
    result.steps[part] = step
    if step < total:
        _save(model, tc, state, data, out)
        result.stopped.append(part)
        log(
            f"[{part}] time budget reached at step {step}/{total}: checkpoint written; "
            "resume continues it"
        )
        return
    state.done = sorted({*state.done, part}, key=PARTS.index)
    _save(model, tc, state, data, out)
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
    loop: LoopSettings,
    batch_bytes: int | None = None,
) -> Generator[Batch, None, None]:
    """The training batch of each step, from its own (seed, part, step) generator, so the
    sequence is the same inline or prefetched by background threads or worker processes."""

    def make(step: int) -> Batch:
        rng = np.random.default_rng((seed, pid, step))
        return data.sample(
            "train",
            bs,
            rng,
            scene=draw.scene,
            offset=draw.offset,
            cold_start=draw.cold_start,
            augmentation=draw.augmentation,
        )

    threads = loop.data_threads
    if loop.data_workers > 0:
        aug = draw.augmentation
        if aug is not None and aug.speed != (1.0, 1.0):
            data._quats()  # converted once here, so the forked workers share it
        yield from prefetched(make, steps, loop.data_workers, batch_bytes=batch_bytes)
        return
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
    model: Model, part: Part, tc: TrainConfig, batches: list[Batch], dev: torch.device, seed: int
) -> float:
    model.eval()
    total = 0.0
    with torch.no_grad(), torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(seed)  # the same diffusion timesteps at every validation
        for b in batches:
            total += float(_loss(model, part, b.to(dev), tc)[0])
    return total / len(batches)


def _init_from(
    model: Model, state: TrainState, source: Path, parts: Sequence[Part], arg: PartArg, log: Log
) -> None:
    """Start a fresh run from `source`: S²Fusion parts, or a whole baseline. A run of "all"
    leaves the model of the other kind fresh; naming a part of the wrong kind is an error."""
    src, meta = load_checkpoint(source)
    if isinstance(model, S2Fusion) and isinstance(src, S2Fusion):
        _init_parts(model, src, meta, state, source, parts, log)
    elif isinstance(model, Baseline) and isinstance(src, Baseline):
        _copy_fitting(model, src, source, "baseline")
        _record_init(state, meta, source, ["baseline"])
        log(f"[baseline] weights and feature statistics copied from {source}")
    elif arg != "all":
        want = "an S²Fusion" if isinstance(model, S2Fusion) else "a baseline"
        raise ValueError(f"{source}: not {want} checkpoint (kind {meta.get('kind')!r})")


def _init_parts(
    model: S2Fusion,
    src: S2Fusion,
    meta: dict,
    state: TrainState,
    source: Path,
    parts: Sequence[Part],
    log: Log,
) -> None:
    """Copy `parts`' weights and the feature statistics from the S²Fusion `src`; the denoiser
    brings its scene encoder, which it was trained with."""
    for part in parts:
        _copy_fitting(getattr(model, part), getattr(src, part), source, part)
    if "denoiser" in parts:
        if (model.scene_encoder is None) != (src.scene_encoder is None):
            raise ValueError(f"{source}: part 'denoiser' was trained with use_scene different")
        if model.scene_encoder is not None and src.scene_encoder is not None:
            _copy_fitting(model.scene_encoder, src.scene_encoder, source, "scene encoder")
    model.set_feature_stats(src.feat_mean.clone(), src.feat_std.clone())
    _record_init(state, meta, source, list(parts))
    log(f"[s2fusion] {', '.join(parts)} and feature statistics copied from {source}")


def _copy_fitting(mine: torch.nn.Module, theirs: torch.nn.Module, source: Path, what: str) -> None:
    """Load `theirs`' weights into `mine`, or a clear error when the sizes differ."""
    a, b = mine.state_dict(), theirs.state_dict()
    bad = [k for k in a if k not in b or b[k].shape != a[k].shape] + [k for k in b if k not in a]
    if bad:
        raise ValueError(
            f"{source}: part {what!r} does not fit this config (e.g. {bad[0]!r}); "
            "it must have been trained with the same sizes and conditioning"
        )
    mine.load_state_dict(b)


def _record_init(state: TrainState, meta: dict, source: Path, parts: list[str]) -> None:
    """Copied parts count as trained, with the source's steps (the base of their fine-tuning)."""
    steps = {p: int(meta.get("meta", {}).get("steps", {}).get(p, 0)) for p in parts}
    state.done = sorted({*state.done, *parts}, key=PARTS.index)
    state.steps.update(steps)
    state.init_from = {
        "file": str(source),
        "sha256": meta.get("sha256"),
        "parts": parts,
        "steps": steps,
    }


def _save(model: Model, tc: TrainConfig, state: TrainState, data: WindowDataset, out: Path) -> None:
    meta = {k: v for k, v in state.to_dict().items() if k != "optim"}  # the run's record
    _write_weights(out / f"{model.kind}.pt", model, tc, data, meta)
    # Temp file then rename, like the checkpoint: a kill mid-write must not truncate the state.
    state_path = out / f"{model.kind}.state.pt"
    tmp = state_path.with_name(state_path.name + ".tmp")
    torch.save(state.to_dict(), tmp)
    tmp.replace(state_path)


def _snapshot(
    model: Model,
    tc: TrainConfig,
    state: TrainState,
    data: WindowDataset,
    out: Path,
    part: Part,
    step: int,
) -> None:
    """The weights at `step` as out/snapshots/<kind>-<part>-<step>.pt (for weight averaging or
    picking a step); the training state is not kept with them."""
    (out / "snapshots").mkdir(exist_ok=True)
    path = out / "snapshots" / f"{model.kind}-{part}-{step}.pt"
    meta = {"done": list(state.done), "steps": {**state.steps, part: step}, "snapshot": True}
    _write_weights(path, model, tc, data, meta)


def _write_weights(
    path: Path, model: Model, tc: TrainConfig, data: WindowDataset, meta: dict[str, Any]
) -> None:
    save_checkpoint(path, model, data=data.describe(), meta=meta, train=tc)


def _append(path: Path, part: str, step: int, split: str, loss: float, logs: dict) -> None:
    row = {"part": part, "step": step, "split": split, "loss": loss, **logs, "time": time.time()}
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
