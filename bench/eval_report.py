"""The model card's evaluation report: every variant on the Bandai validation split and on CMU 02.

Each set's ground truth is read and retargeted ONCE (cached in OUT/ground_truth/<set>.npz) and
reused by every variant; each variant runs the batched streaming sampler (`model.eval_batch`).
Every variant × set result goes to OUT/runs/<variant>__<set>.json as soon as it is done, and a
rerun skips the ones already there (for the same clips), so a killed run resumes. At the end:
OUT/report.json, OUT/report.md, OUT/per_joint_mpjpe.png and OUT/loss_curves.png.

.venv/bin/python bench/eval_report.py --checkpoints checkpoints \\
    --bandai ../shared/data/mocap/bandai-namco-1 ../shared/data/mocap/bandai-namco-2 \\
    --cmu ../shared/data/mocap/cmu-02 --out eval --history checkpoints/history.jsonl

Prints one JSON object (where the report is, runs done / skipped, seconds) on stdout; progress
goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import reduce
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.data.readers import find_mocap_files
from model.eval_batch import InferenceSettings, apply
from model.evaluate import (
    FileResult,
    GroundTruth,
    clip_scene,
    evaluate_clips,
    load_ground_truth,
    summarize,
    val_files,
)
from model.scene import Scene

SETS = ("bandai", "cmu")
ABLATION_OVERRIDES = {"temperature": 0.0}
# (metric key, column title with unit) of the report's main tables.
COLUMNS = (
    ("mpjre_deg", "MPJRE (°)"),
    ("mpjpe_mm", "MPJPE (mm)"),
    ("mpjve_mm_s", "MPJVE (mm/s)"),
    ("jitter_1e2_m_s3", "Jitter (10² m/s³)"),
    ("fs_mm", "FS (mm)"),
    ("hand_pe_mm", "Hand PE (mm)"),
    ("upper_pe_mm", "Upper PE (mm)"),
    ("lower_pe_mm", "Lower PE (mm)"),
    ("penetration_pct", "Penetration (%)"),
    ("seam_jump_mm", "Seam jump (mm)"),
)
SHIFT = 0.3  # metres: motion and scene floor lifted together (up) or lowered (down)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Variant:
    name: str
    checkpoint: str  # relative to --checkpoints
    mode: str  # "streaming" | "offline"
    settings: InferenceSettings = field(default_factory=InferenceSettings)
    world_offset: float = 0.0
    sets: tuple[str, ...] = SETS


def variants(args: argparse.Namespace) -> list[Variant]:
    """The issue's variant list (names are the run files' and the report's row names)."""
    service = InferenceSettings(
        stride=args.service_stride, steps=args.service_steps, guidance=args.service_guidance == "on"
    )
    n = args.stride_ablations
    ablate = InferenceSettings(stride=n)
    out = [
        Variant("s2fusion-streaming", "s2fusion.pt", "streaming", service),
        Variant("s2fusion-offline", "s2fusion.pt", "offline"),
        Variant("baseline-streaming", "baseline.pt", "streaming", service),
        Variant("baseline-offline", "baseline.pt", "offline"),
        Variant(f"full@stride{n}", "s2fusion.pt", "streaming", ablate),
    ]
    out += _switch_rows(args.checkpoints / "s2fusion.pt", n)
    # The hand alignment acts on any model's published pose: the baseline with and without it.
    out.append(Variant(f"baseline@stride{n}", "baseline.pt", "streaming", ablate))
    out.append(Variant("baseline-no-hand-alignment", "baseline.pt", "streaming",
                       InferenceSettings(n, overrides={"align_hands": False})))  # fmt: skip
    # The ablation files predate the temperature setting: they sample as the shipped model does.
    short = InferenceSettings(n, overrides=dict(ABLATION_OVERRIDES))
    for name in ("full-200", "no-scene-200", "no-pae-200"):
        out.append(Variant(name, f"ablations/{name}.pt", "streaming", short))
    # The shift check with the floor read from the scene (the default) and without it (the
    # learned scene feature alone).
    no_anchor = InferenceSettings(n, overrides={"floor_anchor": False})
    shift_sets = tuple(args.shift_sets)
    out.append(Variant(f"full@stride{n}-no-anchor", "s2fusion.pt", "streaming", no_anchor,
                       0.0, shift_sets))  # fmt: skip
    for base, path, settings in (
        (f"full@stride{n}", "s2fusion.pt", ablate),
        (f"full@stride{n}-no-anchor", "s2fusion.pt", no_anchor),
        ("full-200", "ablations/full-200.pt", short),
        ("no-scene-200", "ablations/no-scene-200.pt", short),
    ):
        for word, off in (("up", SHIFT), ("down", -SHIFT)):
            name = f"{base}_{word}{SHIFT:g}m"
            out.append(Variant(name, path, "streaming", settings, off, shift_sets))
    return out


SWITCHES = (
    ("prior", "use_prior"),
    ("penetration-guidance", "guidance.penetration"),
    ("phase-guidance", "guidance.phase"),
    ("hand-alignment", "align_hands"),
    ("foot-alignment", "align_feet"),
)


def _switch_rows(checkpoint: Path, stride: int) -> list[Variant]:
    """One row per switch, flipped from the shipped setting: `no-X` where the model ships with
    X on, `with-X` where it ships with X off (all on when the checkpoint is missing)."""
    sp = load_checkpoint(checkpoint)[0].sampling if checkpoint.is_file() else None
    rows = []
    for label, key in SWITCHES:
        on = sp is None or bool(reduce(getattr, key.split("."), sp))
        rows.append(Variant(f"{'no' if on else 'with'}-{label}", "s2fusion.pt", "streaming",
                            InferenceSettings(stride, overrides={key: not on})))  # fmt: skip
    return rows


# --- ground truth, once per set ------------------------------------------------------------------


def set_files(args: argparse.Namespace, set_name: str, val_clips: list[str] | None) -> list[Path]:
    if set_name == "bandai":
        if not val_clips:
            raise ValueError("no checkpoint under --checkpoints records data.val_clips (bandai)")
        files = val_files(args.bandai, val_clips)
        _log(f"[report] bandai: found all {len(files)} validation clips under {args.bandai}")
    else:
        files = find_mocap_files([args.cmu])
        _log(f"[report] cmu: {len(files)} files under {args.cmu}")
    return files[: args.quick_clips] if args.quick else files


def clip_label(path: Path) -> str:
    """Bandai's content / style names (labels.json indices into cfg/*_label.txt), else the
    folder name (CMU)."""
    name = path.name.split(".")[0]
    for folder in (path.parent, path.parent.parent):
        labels = folder / "labels.json"
        if labels.is_file():
            lab = json.loads(labels.read_text()).get(name)
            if lab is None:
                break
            words = []
            for kind in ("content", "style"):
                table = (folder / "cfg" / f"{kind}_label.txt").read_text().split()
                words.append(table[lab[kind]].split("_", 1)[-1])
            return " / ".join(words)
    return path.parent.name


def ground_truth(files: list[Path], cache: Path) -> tuple[list[GroundTruth], list[str]]:
    """The set's clips (read from `cache` when it holds exactly these files) and labels."""
    names = [str(f) for f in files]
    if cache.is_file():
        with np.load(cache) as z:
            if z["files"].tolist() == names:
                starts = z["starts"]
                clips = [
                    GroundTruth(
                        str(z["names"][i]),
                        *(z[k][starts[i] : starts[i + 1]].astype(np.float64) for k in _GT_KEYS),
                    )
                    for i in range(len(files))
                ]
                return clips, z["labels"].tolist()
    t0 = time.monotonic()
    clips = []
    for i, f in enumerate(files, start=1):
        clips.append(load_ground_truth(f, 30.0))  # an .amc finds the .asf beside it
        if i % 50 == 0 or i == len(files):
            _log(f"[report] ground truth {i}/{len(files)} ({time.monotonic() - t0:.0f} s)")
    labels = [clip_label(f) for f in files]
    cache.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.concatenate([getattr(c, k) for c in clips]) for k in _GT_KEYS}
    lengths = [c.num_frames for c in clips]
    tmp = cache.with_name(cache.stem + ".tmp.npz")
    np.savez(
        tmp,
        files=np.array(names),
        names=np.array([c.name for c in clips]),
        labels=np.array(labels),
        starts=np.concatenate([[0], np.cumsum(lengths)]),
        **arrays,  # type: ignore[arg-type]
    )
    tmp.replace(cache)  # whole or absent: a killed run never leaves a cache it cannot read
    return clips, labels


_GT_KEYS = ("joints", "local_rot", "tracker_pos", "tracker_quat")


# --- one variant on one set ---------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    variant: Variant
    set_name: str
    checkpoint: Path
    gt_cache: Path
    out: Path
    batch: int
    threads: int
    seed: int


def run_task(task: Task) -> str:
    """Evaluate one variant on one set and write its run JSON; returns its path."""
    torch.set_num_threads(task.threads)
    v = task.variant
    files, clips, labels, scenes = _prepared(task.gt_cache, task.seed)
    model, meta = load_checkpoint(task.checkpoint)
    used = apply(model, v.settings)
    if v.mode == "offline":
        used["stride"] = model.cfg.window
    t0 = time.monotonic()
    total = sum(c.num_frames for c in clips)
    done = {"clips": 0, "frames": 0}

    def progress(i: int, res: FileResult) -> None:
        done["clips"] += 1
        done["frames"] += len(res.gt_joints)
        eta = (time.monotonic() - t0) * (total - done["frames"]) / done["frames"]
        _log(
            f"[{v.name} {task.set_name}] clip {done['clips']}/{len(clips)} {res.name}: MPJPE "
            f"{res.metrics['mpjpe_mm']:.1f} mm, ETA {eta:.0f} s"
        )

    results = evaluate_clips(
        model, clips, mode=v.mode, settings=v.settings, world_offset=v.world_offset,  # type: ignore[arg-type]
        seed=task.seed, batch=task.batch, on_done=progress, clip_scenes=scenes,
    )  # fmt: skip
    summary = summarize(results)
    run = {
        "variant": v.name,
        "set": task.set_name,
        "checkpoint": str(task.checkpoint),
        "sha256": meta.get("sha256"),
        "settings": {
            "mode": v.mode,
            **used,
            "world_offset_m": v.world_offset,
            "seed": task.seed,
            "batch": task.batch,
        },
        "spec": spec(task, files),
        "labels": dict(zip([c.name for c in clips], labels, strict=True)),
        "seconds": time.monotonic() - t0,
        **summary,
    }
    task.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = task.out.with_name(task.out.name + ".tmp")
    tmp.write_text(json.dumps(run, indent=1) + "\n")
    tmp.replace(task.out)  # a kill never leaves a half-written run that a rerun would skip
    _log(f"[report] wrote {task.out} ({run['seconds']:.0f} s)")
    return str(task.out)


# Per process: each set's clips and their synthesized scenes, made once for all its runs.
Prepared = tuple[list[Path], list[GroundTruth], list[str], list[Scene]]
_PREPARED: dict[tuple[Path, int, int], Prepared] = {}


def _prepared(cache: Path, seed: int) -> Prepared:
    key = (cache, cache.stat().st_mtime_ns, seed)  # a rebuilt cache is read again
    if key not in _PREPARED:
        with np.load(cache) as z:
            files = [Path(f) for f in z["files"].tolist()]
        clips, labels = ground_truth(files, cache)
        scenes = [clip_scene(gt, None, 0.0, seed) for gt in clips]
        _PREPARED[key] = (files, clips, labels, scenes)
    return _PREPARED[key]


def spec(task: Task, files: list[Path]) -> dict[str, Any]:
    """What a run's result depends on: a finished run is reused only when all of it is equal
    (the batch size is left out: it changes results by rounding only)."""
    st = task.checkpoint.stat()
    v = task.variant
    return {
        "clips": [str(f) for f in files],
        "checkpoint": [str(task.checkpoint), st.st_size, st.st_mtime_ns],
        "mode": v.mode,
        "settings": asdict(v.settings),
        "world_offset_m": v.world_offset,
        "seed": task.seed,
    }


def finished(task: Task, files: list[Path]) -> bool:
    if not task.out.is_file():
        return False
    try:
        return bool(json.loads(task.out.read_text()).get("spec") == spec(task, files))
    except ValueError:
        return False


# --- the report ---------------------------------------------------------------------------------


def load_runs(out: Path) -> dict[str, dict[str, dict[str, Any]]]:
    runs: dict[str, dict[str, dict[str, Any]]] = {}
    for path in sorted((out / "runs").glob("*__*.json")):
        run = json.loads(path.read_text())
        runs.setdefault(run["set"], {})[run["variant"]] = run
    return runs


def shift_rows(runs: dict[str, dict[str, dict[str, Any]]], n: int) -> list[dict[str, Any]]:
    rows = []
    for set_name, by_variant in runs.items():
        for base in (f"full@stride{n}", f"full@stride{n}-no-anchor", "full-200", "no-scene-200"):
            ref = by_variant.get(base)
            for suffix, off in (("", 0.0), (f"_up{SHIFT:g}m", SHIFT), (f"_down{SHIFT:g}m", -SHIFT)):
                run = by_variant.get(base + suffix)
                if run is None:
                    continue
                m = run["overall"]
                row = {"model": base, "set": set_name, "offset_m": off}
                row |= {k: m[k] for k in ("mpjpe_mm", "lower_pe_mm", "fs_mm", "penetration_pct")}
                if ref is not None:
                    row["delta_mpjpe_mm"] = m["mpjpe_mm"] - ref["overall"]["mpjpe_mm"]
                rows.append(row)
    return rows


def worst_clips(run: dict[str, Any], k: int = 5) -> list[dict[str, Any]]:
    per_file = run["per_file"]
    names = sorted(per_file, key=lambda n: -per_file[n]["mpjpe_mm"])[:k]
    return [
        {
            "clip": n,
            "label": run["labels"].get(n, ""),
            "mpjpe_mm": per_file[n]["mpjpe_mm"],
            "lower_pe_mm": per_file[n]["lower_pe_mm"],
        }
        for n in names
    ]


SETTING_KEYS = ("mode", "stride", "steps", "guidance", "guidance.penetration", "guidance.phase",
                "use_prior", "floor_anchor", "temperature", "align_hands",
                "align_feet", "world_offset_m", "seed")  # fmt: skip
NOTE = (
    "Metrics: per-clip values averaged weighted by frame count; MPJRE is the geodesic angle; "
    "the scene of each clip is its ground plane plus seeded furniture clear of the motion."
)


def markdown(report: dict[str, Any]) -> str:
    lines = ["# Evaluation report", "", f"Generated {report['generated']}.", ""]
    for set_name, by_variant in report["sets"].items():
        lines += [f"## {set_name}: all variants", ""]
        lines.append("| variant | clips | frames | " + " | ".join(t for _, t in COLUMNS) + " |")
        lines.append("|---" * (3 + len(COLUMNS)) + "|")
        for name, run in by_variant.items():
            m = run["overall"]
            cells = [f"{m[k]:.2f}" if k in m else "–" for k, _ in COLUMNS]
            lines.append(
                f"| {name} | {run['files']} | {run['frames']} | " + " | ".join(cells) + " |"
            )
        lines.append("")
    lines += ["## Scene shift (motion and scene floor moved together)", ""]
    lines += ["| model | set | offset (m) | MPJPE (mm) | Δ MPJPE (mm) | Lower PE (mm) | FS (mm) |"
              " Penetration (%) |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in report["scene_shift"]:
        delta = f"{r['delta_mpjpe_mm']:+.2f}" if "delta_mpjpe_mm" in r else "–"
        lines.append(
            f"| {r['model']} | {r['set']} | {r['offset_m']:+.1f} | {r['mpjpe_mm']:.2f} | {delta} | "
            f"{r['lower_pe_mm']:.2f} | {r['fs_mm']:.2f} | {r['penetration_pct']:.2f} |"
        )
    for set_name, rows in report["worst_clips"].items():
        lines += ["", f"## Worst 5 clips, s2fusion-streaming, {set_name}", ""]
        lines += ["| clip | label | MPJPE (mm) | Lower PE (mm) |", "|---|---|---|---|"]
        lines += [
            f"| {r['clip']} | {r['label']} | {r['mpjpe_mm']:.2f} | {r['lower_pe_mm']:.2f} |"
            for r in rows
        ]
    lines += ["", "## Settings of every row", ""]
    keys = SETTING_KEYS
    lines += ["| variant | set | checkpoint | " + " | ".join(keys) + " | seconds |"]
    lines.append("|---" * (4 + len(keys)) + "|")
    for set_name, by_variant in report["sets"].items():
        for name, run in by_variant.items():
            s = run["settings"]
            given = " | ".join(str(s.get(k, "")) for k in keys)
            ckpt = Path(run["checkpoint"]).name
            lines.append(f"| {name} | {set_name} | {ckpt} | {given} | {run['seconds']:.0f} |")
    lines += ["", NOTE, ""]
    return "\n".join(lines)


def plot_per_joint(runs: dict[str, dict[str, dict[str, Any]]], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.skeleton import JOINT_NAMES

    sets = [s for s in runs if "s2fusion-streaming" in runs[s] or "baseline-streaming" in runs[s]]
    if not sets:
        return False
    fig, axes = plt.subplots(len(sets), 1, figsize=(12, 3.5 * len(sets)), squeeze=False)
    x = np.arange(len(JOINT_NAMES))
    for ax, set_name in zip(axes[:, 0], sets, strict=True):
        for j, name in enumerate(("s2fusion-streaming", "baseline-streaming")):
            run = runs[set_name].get(name)
            if run is not None:
                ax.bar(x + (j - 0.5) * 0.4, run["per_joint_mpjpe_mm"], 0.4, label=name)
        ax.set_xticks(x, JOINT_NAMES, rotation=60, ha="right", fontsize=8)
        ax.set_ylabel("MPJPE (mm)")
        ax.set_title(f"per-joint MPJPE, {set_name}")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def _run_name(history: Path) -> str:
    """`run/history.jsonl` → run; `full-200.history.jsonl` → full-200."""
    stem = history.name.removesuffix(".jsonl").removesuffix("history").rstrip("._-")
    return stem or history.parent.name


def plot_losses(histories: list[Path], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points: dict[str, list[tuple[str, str, int, float]]] = {}
    for h in histories:
        for lineno, line in enumerate(h.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                p = json.loads(line)
                points.setdefault(p["part"], []).append(
                    (_run_name(h), p["split"], int(p["step"]), float(p["loss"]))
                )
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{h}:{lineno}: not a history line ({exc})") from exc
    if not points:
        return False
    fig, axes = plt.subplots(1, len(points), figsize=(4.5 * len(points), 3.5), squeeze=False)
    for ax, (part, pts) in zip(axes[0], points.items(), strict=True):
        for run, split in sorted({(r, s) for r, s, _, _ in pts}):
            xy = sorted((st, lo) for r, s, st, lo in pts if r == run and s == split)
            ax.plot(
                *zip(*xy, strict=True), "-" if split == "train" else "--", label=f"{run} {split}"
            )
        ax.set_title(part)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("loss")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


ROW_KEYS = ("overall", "per_joint_mpjpe_mm", "settings", "files", "frames", "seconds",
            "checkpoint", "sha256")  # fmt: skip


def _row(run: dict[str, Any]) -> dict[str, Any]:
    return {k: run[k] for k in ROW_KEYS}


def build_report(args: argparse.Namespace, service: dict[str, Any]) -> dict[str, Any]:
    runs = load_runs(args.out)
    order = [v.name for v in variants(args)]
    sets = {s: {n: runs[s][n] for n in order if n in runs[s]} for s in SETS if s in runs}
    report = {
        "generated": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "service_settings": service,
        "stride_ablations": args.stride_ablations,
        "quick": args.quick,
        "sets": {s: {n: _row(r) for n, r in by.items()} for s, by in sets.items()},
        "scene_shift": shift_rows(sets, args.stride_ablations),
        "worst_clips": {
            s: worst_clips(by["s2fusion-streaming"])
            for s, by in sets.items()
            if "s2fusion-streaming" in by
        },
    }
    (args.out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (args.out / "report.md").write_text(markdown(report))
    if not plot_per_joint(sets, args.out / "per_joint_mpjpe.png"):
        _log("[report] warning: no streaming runs: per_joint_mpjpe.png not written")
    if not plot_losses(args.history, args.out / "loss_curves.png"):
        _log("[report] warning: no --history lines: loss_curves.png not written")
    return report


# --- command line -------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoints", type=Path, required=True, help="folder of s2fusion.pt etc.")
    p.add_argument("--bandai", type=Path, nargs="+", default=[], help="Bandai dataset folders")
    p.add_argument("--cmu", type=Path, default=None, help="CMU 02 folder (ASF/AMC)")
    p.add_argument("--out", type=Path, required=True, help="report folder (runs/ resume from it)")
    p.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS), help="sets to run")
    p.add_argument(
        "--shift-sets", nargs="+", choices=SETS, default=["bandai"], help="sets of the ±0.3 m runs"
    )
    p.add_argument("--stride-ablations", type=int, default=60, help="stride of the ablation rows")
    # The service's latency mode (docs/training.md); the *-streaming rows use these.
    p.add_argument("--service-stride", type=int, default=1, help="*-streaming rows' stride")
    p.add_argument("--service-steps", type=int, default=1, help="*-streaming rows' steps K")
    p.add_argument("--service-guidance", choices=("on", "off"), default="off")
    p.add_argument("--history", type=Path, nargs="*", default=[], help="history.jsonl files")
    p.add_argument("--workers", type=int, default=1, help="processes running variants at once")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process")
    p.add_argument("--batch", type=int, default=32, help="windows per forward pass")
    p.add_argument("--seed", type=int, default=0, help="sampler and scene seed")
    p.add_argument(
        "--only", nargs="+", default=None, metavar="VARIANT",
        help="run only these rows (their names in the report); the report covers the runs in OUT",
    )  # fmt: skip
    p.add_argument("--quick", action="store_true", help="only the first --quick-clips per set")
    p.add_argument("--quick-clips", type=int, default=3, help="clips per set with --quick")
    args = p.parse_args(argv)
    unknown = sorted(set(args.only or ()) - {v.name for v in variants(args)})
    if unknown:
        p.error(f"--only: unknown variant(s) {unknown}; see the report's row names")
    if "bandai" in args.sets and not args.bandai:
        p.error("--bandai is required for the bandai set (or leave it out of --sets)")
    if "cmu" in args.sets and args.cmu is None:
        p.error("--cmu is required for the cmu set (or leave it out of --sets)")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    t0 = time.monotonic()
    torch.set_num_threads(args.threads)
    service = {
        "stride": args.service_stride,
        "steps": args.service_steps,
        "guidance": args.service_guidance == "on",
    }
    _log(f"[report] service settings (the *-streaming rows): {service}")
    val_clips = None
    for name in ("s2fusion.pt", "baseline.pt"):
        if (args.checkpoints / name).is_file():
            val_clips = load_checkpoint(args.checkpoints / name)[1].get("data", {}).get("val_clips")
            if val_clips:
                break
    tasks, skipped, missing = [], 0, set()
    for set_name in args.sets:
        files = set_files(args, set_name, val_clips)
        cache = args.out / "ground_truth" / f"{set_name}.npz"
        ground_truth(files, cache)
        for v in variants(args):
            if args.only is not None and v.name not in args.only:
                continue
            ckpt = args.checkpoints / v.checkpoint
            if set_name not in v.sets:
                continue
            if not ckpt.is_file():
                missing.add(str(ckpt))
                continue
            out = args.out / "runs" / f"{v.name}__{set_name}.json"
            task = Task(v, set_name, ckpt, cache, out, args.batch, args.threads, args.seed)
            if finished(task, files):
                skipped += 1
            else:
                tasks.append(task)
    for m in sorted(missing):
        _log(f"[report] warning: {m} missing: its rows are skipped")
    _log(f"[report] {len(tasks)} runs to do, {skipped} already done (skipped)")
    if args.workers > 1 and len(tasks) > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            list(pool.imap_unordered(run_task, tasks))
    else:
        for task in tasks:
            run_task(task)
    build_report(args, service)
    summary = {
        "report": str(args.out / "report.md"),
        "runs_done": len(tasks),
        "runs_skipped": skipped,
        "missing_checkpoints": sorted(missing),
        "seconds": round(time.monotonic() - t0, 1),
        "settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
    }
    print(json.dumps(summary, default=str))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
