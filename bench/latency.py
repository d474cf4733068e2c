"""Service latency and accuracy under load: REAL servers on loopback, N sessions each.

Each level starts N sessions on a real `s2stream serve` (a subprocess), each replaying its own
recording (`bench.latency_inputs`: distinct mocap clips with ground truth, or the demo recording at
distinct offsets when ../shared/data is absent) at device rate through a fake HID hub read by the
real HID driver (`replay+hid:`, looped, 3 ms pacing jitter, seeded per session), started at random
moments a fraction of a frame and more apart, one binary subscriber each (world positions). After
a warm-up, `--seconds` are measured. Per level:

- latency (p50/p90/p99/max, ms) from each frame's timestamps: assemble (t_capture → assembled),
  queue (→ model start), model (→ model end), publish (→ t_publish), end to end to t_publish and
  to the client's receipt;
- frames dropped for every cause: model backlog, subscriber queues and the gaps in `seq` the
  clients saw, assembler drops and invalid frames (the session object's counters, all of whose
  growth is also listed), grid frames missing from the streams, held frames;
- frames per second per session (min and mean), the frames' `stride` and `adaptive_stride` flag,
  the session objects' `stride_effective` and the `s2stream_session_stride` gauge, sampled;
- CPU: the whole server's cores busy, the `model-worker*` threads' (per-thread /proc), the
  busiest threads, the worker's busy share where /v1/status has it;
- session states (final, events seen, samples not live), HTTP 503 refusals (admission control:
  the level then reports how many sessions ran);
- accuracy: MPJPE (mm, 22 joints, world positions) of every stream against its input's ground
  truth, past each stream's first window (cold start), frames paired with the moment of the input
  they show (`bench.latency_pairing`: the grid point from t_capture, the server's clock mapping
  from a two-second recording made during the warm-up; held frames are not paired, and the error
  of the tracked head and wrists, which follow the trackers, shows whether the pairing holds);
  and against the REFERENCE, one unloaded session at stride 1 over the same input on the old
  path: ΔMPJPE (%) over the moments both have, and the mean joint distance to the reference at
  the same moment;
- the load average before and after (each level and the run) and the command line.

`--baseline-source DIR` runs a second server from another source tree (e.g. `git worktree add
/tmp/base a659f9b`) with this virtual environment: the references (one per input) and
`--baseline-levels` there; without it the references run on the new server. `--server-env
KEY=VALUE` settings go to the new server only (an older server refuses keys it does not know).
One JSON object (`"new"`, `"baseline"`, `"reference"`, `"comparison"`) on stdout or `--out`;
progress on stderr.

    # development (one server, two levels and two references: under a minute and a half):
    .venv/bin/python bench/latency.py --seconds 8 --sessions 1,2
    # the closing run (both paths, every level, 60 s each, the 8 references: about 15 minutes):
    git worktree add /tmp/base a659f9b
    .venv/bin/python bench/latency.py --sessions 1,2,4,8 --baseline-source /tmp/base \\
        --out bench/results/latency.json
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as `python bench/latency.py`: make `bench.*` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.latency_inputs import BenchInput, make_inputs
from bench.latency_level import LevelRun, Player, Timing, run_level
from bench.latency_report import Paired, accuracy, level_figures
from bench.latency_server import Server, ServerSpec

REPO = Path(__file__).resolve().parents[1]
FPS = 30  # the model's frame grid
REFERENCE_SAMPLER = {"stride": 1}
PAIRING = (
    "frame → grid point from t_capture (last grid time before it, capped by the next frame's); "
    "grid point → device time by the server's clock offsets, read from a 2 s server-side "
    "recording of each session during the warm-up; device time → pass of the looped replay → "
    "the recording's moment; ground truth and reference linearly interpolated at that moment"
)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.warmup < args.probe_seconds + 2.5:
        parser.error("--warmup must leave 2.5 s besides --probe-seconds (clock settling, stop)")
    if args.baseline_source and not (args.baseline_source / "service").is_dir():
        parser.error(f"--baseline-source: {args.baseline_source} is not a source tree")
    head = {
        "bench": "service_latency",
        "command": " ".join(["bench/latency.py", *(sys.argv[1:] if argv is None else argv)]),
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu_count": os.cpu_count(),
        "loadavg_before": [round(x, 2) for x in os.getloadavg()],
    }
    t_run = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="s2bench-latency-"))
    try:
        result = head | _run(args, tmp)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    result.update(
        duration_s=round(time.monotonic() - t_run, 1),
        loadavg_after=[round(x, 2) for x in os.getloadavg()],
    )
    emit(result, args.out, _log)
    return 0


def _run(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    checkpoint = _checkpoint(args.checkpoint, tmp)
    n_inputs = max([*args.sessions, *(args.baseline_levels or [])])
    _log(f"making {n_inputs} inputs under {tmp}")
    kind, inputs = make_inputs(
        tmp / "inputs", n_inputs, max_clip_s=args.max_clip_s, clips=args.clips
    )
    _log(kind)
    timing = Timing(args.warmup, args.seconds, args.probe_seconds, args.stagger_frames)
    ctx = _Context(args, tmp, checkpoint, inputs, timing, np.random.default_rng(args.seed))
    new = ServerSpec("new", REPO, dict(args.server_env))
    base = ServerSpec("baseline", args.baseline_source) if args.baseline_source else None
    ref_spec = None if args.no_reference else (base or new)
    sections: dict[str, Any] = {}
    for spec, levels in ((new, args.sessions), (base, args.baseline_levels or args.sessions)):
        if spec is not None:
            sections[spec.label] = ctx.section(spec, levels, references=spec is ref_spec)
    for sec in sections.values():
        for level in sec["levels"]:
            level["accuracy"] = accuracy(level.pop("_paired"), ctx.refs, FPS)
            _log(f"{level['label']}: {_line(level)}")
    for r in ctx.ref_runs:
        ref = ctx.refs.get(r["input"])
        r["accuracy"] = None if ref is None else accuracy([ref], {}, FPS)
    return {
        "settings": {
            "seconds_per_level": args.seconds,
            "warmup_s": args.warmup,
            "probe_s": args.probe_seconds,
            "stagger_frames": args.stagger_frames,
            "seed": args.seed,
            "scene": args.scene,
            "sampler_requested": ctx.sampler,
            "player": f"replay+hid:FILE?loop=1&jitter_ms={args.jitter_ms:g}&seed=<session index>",
        },
        "model": {"checkpoint": str(args.checkpoint), "sha256": _sha256(checkpoint)},
        "inputs": {"kind": kind, "items": [_describe(i) for i in _distinct(inputs)]},
        "pairing": PAIRING,
        "new": sections.get("new"),
        "baseline": sections.get("baseline"),
        "reference": None
        if ref_spec is None
        else {"server": ref_spec.label, "sampler": REFERENCE_SAMPLER, "runs": ctx.ref_runs},
        "comparison": _comparison(sections),
    }


class _Context:
    """What every level of the run shares: settings, inputs, the temporary folder, references."""

    def __init__(
        self,
        args: argparse.Namespace,
        tmp: Path,
        checkpoint: Path | None,
        inputs: list[BenchInput],
        timing: Timing,
        rng: np.random.Generator,
    ) -> None:
        self.args, self.tmp, self.checkpoint, self.inputs = args, tmp, checkpoint, inputs
        self.timing, self.rng = timing, rng
        self.player = Player(args.jitter_ms)
        self.sampler = _sampler(args)
        self.refs: dict[str, Paired] = {}  # input name → its reference stream
        self.ref_runs: list[dict[str, Any]] = []

    def section(self, spec: ServerSpec, levels: list[int], *, references: bool) -> dict[str, Any]:
        """One server's run: the references first if it holds them, then its levels."""
        with self.server(spec) as srv:
            status = srv.status()
            if references:
                for inp in _distinct(self.inputs):
                    one = [(inp, self.inputs.index(inp))]
                    fig, paired = self.level(srv, one, REFERENCE_SAMPLER, self.ref_seconds(inp))
                    if paired:
                        self.refs[inp.name] = paired[0]
                    self.ref_runs.append({"input": inp.name, **_short(fig)})
            runs = []
            for n in levels:
                sessions = list(zip(self.inputs[:n], range(n), strict=True))
                fig, paired = self.level(srv, sessions, self.sampler, self.args.seconds)
                runs.append({**fig, "_paired": paired})
        return {
            "source": str(spec.source),
            "server_env": spec.env,
            "model": status.get("model"),
            "untrained": status.get("untrained"),
            "levels": runs,
        }

    def ref_seconds(self, inp: BenchInput) -> float:
        """Long enough to hold every moment the levels' streams show: one pass, or a level."""
        return float(min(self.args.seconds + 4.0, inp.pass_s + 2.0))

    def server(self, spec: ServerSpec) -> Server:
        _log(f"starting the {spec.label} server from {spec.source}")
        return Server(
            spec, checkpoint=self.checkpoint, data_dir=self.tmp, log=self.tmp / f"{spec.label}.log"
        )

    def level(
        self,
        srv: Server,
        sessions: list[tuple[BenchInput, int]],
        sampler: dict[str, Any],
        seconds: float,
    ) -> tuple[dict[str, Any], list[Paired]]:
        """One level: a session per (input, player seed)."""
        n = len(sessions)
        label = f"{srv.spec.label} {n} session{'s' if n > 1 else ''}"
        if sampler is REFERENCE_SAMPLER:
            label = f"{srv.spec.label} reference {sessions[0][0].name}"
        _log(f"{label}: running {seconds:.1f} s after a {self.timing.warmup_s:g} s warm-up")
        run: LevelRun = run_level(
            srv, label, sessions, sampler=sampler, scene=self.args.scene, player=self.player,
            timing=dataclasses.replace(self.timing, seconds=seconds), rng=self.rng,
        )  # fmt: skip
        model = srv.status().get("model") or {}
        fig, paired = level_figures(
            run, fps=FPS, window=int(model.get("window", 120)), recordings=self.tmp / "recordings"
        )
        _log(f"{label}: {_line(fig)}")
        return fig, paired


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--sessions", type=int_list, default=[1, 2, 4, 8], help="levels, e.g. 1,2,4,8")
    p.add_argument("--seconds", type=positive, default=60.0, help="measured per level")
    p.add_argument("--warmup", type=positive, default=6.0, help="before measuring (≥ 4.5)")
    p.add_argument("--probe-seconds", type=positive, default=2.0, help="clock probe recording")
    p.add_argument(
        "--stagger-frames", type=float, default=6.0, help="most frame periods between starts"
    )
    p.add_argument("--seed", type=int, default=0, help="start staggering")
    p.add_argument("--baseline-source", type=Path, default=None, help="source tree of the old path")
    p.add_argument(
        "--baseline-levels", type=int_list, default=None, help="default: the --sessions levels"
    )
    p.add_argument("--no-reference", action="store_true", help="skip the reference runs")
    p.add_argument(
        "--server-env",
        type=_setting,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the NEW server only (e.g. model_workers=2), repeatable",
    )
    p.add_argument("--stride", type=int, default=None, help="sampler stride (default: server's)")
    p.add_argument("--steps", type=int, default=None, help="sampler steps (default: server's)")
    p.add_argument("--guidance", choices=("on", "off"), default=None, help="default: server's")
    p.add_argument("--jitter-ms", type=float, default=3.0, help="replay pacing jitter")
    p.add_argument("--scene", default="simple_room")
    p.add_argument("--max-clip-s", type=positive, default=12.0, help="mocap clips cut to this")
    p.add_argument(
        "--clips",
        type=_existing,
        nargs="+",
        default=None,
        metavar="FILE",
        help="mocap files (BVH, AMC beside its ASF) instead of the CMU subject 02 clips",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=REPO / "checkpoints" / "s2fusion.pt",
        help="model of both servers (copied first); 'untrained' for random weights",
    )
    p.add_argument("--out", type=Path, default=None, help="write the JSON here (else stdout)")
    p.add_argument("--keep", action="store_true", help="keep the temporary folder (logs, probes)")
    return p


def _checkpoint(path: Path, tmp: Path) -> Path | None:
    """A private copy, so both servers load the same bytes whatever happens to the original."""
    if str(path) == "untrained":
        return None
    if not path.is_file():
        raise SystemExit(f"--checkpoint: no file at {path} (or pass 'untrained')")
    copy = tmp / "model" / path.name
    copy.parent.mkdir(parents=True)
    shutil.copy2(path, copy)
    return copy


def _sha256(path: Path | None) -> str | None:
    return None if path is None else hashlib.sha256(path.read_bytes()).hexdigest()


def _sampler(args: argparse.Namespace) -> dict[str, Any]:
    sampler: dict[str, Any] = {}
    if args.stride is not None:
        sampler["stride"] = args.stride
    if args.steps is not None:
        sampler["steps"] = args.steps
    if args.guidance is not None:
        sampler["guidance"] = args.guidance == "on"
    return sampler


def _distinct(inputs: list[BenchInput]) -> list[BenchInput]:
    seen: dict[str, BenchInput] = {}
    for i in inputs:
        seen.setdefault(i.name, i)
    return list(seen.values())


def _describe(i: BenchInput) -> dict[str, Any]:
    gt = 0 if i.truth is None else len(i.truth.pose_ns)
    return {
        "name": i.name,
        "origin": i.origin,
        "pass_s": round(i.pass_s, 3),
        "ground_truth_frames": gt,
    }


def _short(fig: dict[str, Any]) -> dict[str, Any]:
    keys = ("label", "measured_s", "latency_ms", "frames_per_s_per_session", "dropped", "states")
    return {k: fig[k] for k in keys} | {"session": fig["sessions"][0] if fig["sessions"] else None}


def _line(level: dict[str, Any]) -> str:
    lat = level["latency_ms"]["end_to_end_publish"]
    acc = level.get("accuracy") or {}
    return (
        f"{level['sessions_ran']}/{level['sessions_requested']} sessions, end to end p50 "
        f"{lat['p50']} p99 {lat['p99']} ms, min fps {level['frames_per_s_per_session']['min']}, "
        f"server {level['cpu']['server_cores']} cores, load {level['loadavg_after'][0]}"
        + (f", MPJPE {acc.get('mpjpe_mm')} mm, Δ {acc.get('delta_mpjpe_pct')} %" if acc else "")
    )


def _comparison(sections: dict[str, Any]) -> list[dict[str, Any]]:
    rows: dict[int, dict[str, Any]] = {}
    for label, sec in sections.items():
        for lv in sec["levels"]:
            lat, acc = lv["latency_ms"], lv["accuracy"]
            rows.setdefault(lv["sessions_requested"], {"sessions": lv["sessions_requested"]})[
                label
            ] = {
                "sessions_ran": lv["sessions_ran"],
                "end_to_end_publish_ms": {k: lat["end_to_end_publish"][k] for k in ("p50", "p99")},
                "end_to_end_receive_ms": {k: lat["end_to_end_receive"][k] for k in ("p50", "p99")},
                "min_fps": lv["frames_per_s_per_session"]["min"],
                "dropped_model_backlog": lv["dropped"]["model_backlog"],
                "sessions_paired": acc["sessions_paired"],
                "mpjpe_mm": acc["mpjpe_mm"],
                "tracked_joints_mm": acc["tracked_joints_mm"],
                "delta_mpjpe_pct": acc["delta_mpjpe_pct"],
                "to_reference_mm": acc["to_reference_mm"],
                "server_cores": lv["cpu"]["server_cores"],
            }
    return [rows[k] for k in sorted(rows)]


def int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 1,2,4, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _existing(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no file {text}")
    return path


def _setting(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return f"S2STREAM_{key.strip().upper()}", value


def emit(result: dict[str, Any], out: Path | None, log: Callable[[str], None]) -> None:
    """The benchmark's JSON into `out`, or on stdout when none is given."""
    text = json.dumps(result, indent=1)
    if out:
        out.write_text(text + "\n")
        log(f"wrote {out}")
    else:
        print(text)


def _log(msg: str) -> None:
    print(f"[latency] {msg}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    urllib.request.getproxies = dict  # loopback only: never consult proxy settings
    sys.exit(main())
