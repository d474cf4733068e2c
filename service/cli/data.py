"""`s2stream data`: look inside mocap files and convert them to SMPL-22 clips.

s2stream data inspect 02_01.amc.gz --asf 02.asf --json
s2stream data convert walk.bvh.gz --out walk.npz --normalize-height
s2stream data convert blender.bvh --out take.npz --up-axis z
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from service.cli.record import register_data_commands

UNITS = ("m", "cm", "mm", "in")
UP_AXES = ("auto", "y", "z")  # model.data.readers.UP_AXES, without importing numpy for --help


def register(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser(
        "data",
        help="inspect mocap files and convert them to SMPL-22 clips",
        description="Inspect mocap files (BVH, CMU ASF/AMC, AMASS .npz) and convert them to "
        "SMPL-22 clips (.npz) for training and replay.",
    )
    cmds = data.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)

    ins = cmds.add_parser(
        "inspect",
        help="print a mocap file's skeleton, frames, fps, duration and unit guess",
        description="Print a mocap file's skeleton (joints and parents), frame count, frame rate, "
        "duration, length-unit guess, and how its joints map onto SMPL-22.",
    )
    _source_args(ins)
    ins.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    ins.set_defaults(func=run_inspect)

    conv = cmds.add_parser(
        "convert",
        help="retarget a mocap file onto SMPL-22 and save it as a clip (.npz)",
        description="Retarget a mocap file onto the SMPL-22 body at 30 fps and save it as an "
        "s2stream clip (.npz): local rotations as quaternions (x, y, z, w), root translation "
        "(pelvis, metres, +Y up), global joint positions, head/wrist tracker poses, fps.",
    )
    _source_args(conv)
    conv.add_argument("--out", type=Path, required=True, help="output clip file (.npz)")
    conv.add_argument(
        "--body",
        choices=("neutral", "male"),
        default="neutral",
        help="SMPL body whose skeleton receives the motion (default: %(default)s)",
    )
    conv.add_argument(
        "--normalize-height",
        nargs="?",
        const=True,
        default=False,
        type=_height,
        metavar="METRES",
        help="scale the root translation so the source's height matches the SMPL body's "
        "(or METRES, when given)",
    )
    conv.add_argument(
        "--fps", type=float, default=30.0, help="output frame rate (default: %(default)s)"
    )
    conv.add_argument(
        "--synonyms",
        type=Path,
        default=None,
        help="TOML/JSON file of extra joint-name synonyms: {smpl_joint: [source names]}",
    )
    conv.set_defaults(func=run_convert)
    register_data_commands(cmds)  # data to-recording (service/cli/record.py)


def _source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE", help="mocap file: .bvh[.gz], .amc[.gz], .npz")
    p.add_argument(
        "--asf", type=Path, default=None, help="ASF skeleton of an .amc file (default: beside it)"
    )
    p.add_argument(
        "--units", choices=UNITS, default=None, help="the file's length unit (default: guessed)"
    )
    p.add_argument(
        "--up-axis",
        choices=UP_AXES,
        default="auto",
        help="the file's up axis; a Z-up file is turned to +Y up (default: %(default)s, detected "
        "from where the head is above the feet)",
    )


def _height(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a height in metres: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"height must be positive, got {text}")
    return value


def run_inspect(args: argparse.Namespace) -> int:
    from model.data.naming import map_joints
    from model.data.readers import inspect_summary, read_mocap

    clip = read_mocap(args.file, asf=args.asf, units=args.units, up_axis=args.up_axis)
    summary = inspect_summary(clip)
    try:
        summary["smpl_map"] = map_joints(clip.joint_names, clip.parents, clip.offsets).describe()
    except ValueError as exc:  # inspecting a file we cannot retarget is still useful
        summary["smpl_map_error"] = str(exc)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_as_text(summary))
    return 0


def _as_text(s: dict[str, Any]) -> str:
    lines = [
        f"{s['name']} ({s['format']})",
        f"  frames   {s['frames']} @ {s['fps']:g} fps = {s['duration_s']:.2f} s",
        f"  units    {s['units_guess']}",
        f"  up axis  {s['meta'].get('up_axis', 'y')} ({s['meta'].get('up_axis_reason', 'given')})",
        f"  joints   {s['num_joints']}",
    ]
    for j in s["joints"]:
        lines.append(f"    {j['name']:<24} parent {j['parent'] or '-'}")
    if "smpl_map" in s:
        lines.append("  SMPL-22 map")
        lines += [f"    {k:<16} <- {v}" for k, v in s["smpl_map"].items()]
    else:
        lines.append(f"  SMPL-22 map: {s['smpl_map_error']}")
    return "\n".join(lines)


def run_convert(args: argparse.Namespace) -> int:
    from model.data.naming import load_synonyms
    from model.data.readers import read_mocap
    from model.data.retarget import retarget

    if args.out.suffix != ".npz":
        raise ValueError(f"{args.out}: the output clip must be an .npz file")
    synonyms = load_synonyms(args.synonyms) if args.synonyms else None
    src = read_mocap(args.file, asf=args.asf, units=args.units, up_axis=args.up_axis)
    clip = retarget(
        src,
        body=args.body,
        normalize_height=args.normalize_height,
        target_fps=args.fps,
        extra_synonyms=synonyms,
    )
    clip.meta["source_file"] = str(args.file)
    clip.meta["source_up_axis"] = src.meta.get("up_axis", "y")
    clip.save(args.out)
    print(
        f"{args.out}: {clip.num_frames} frames @ {clip.fps:g} fps from {src.num_frames} @ "
        f"{src.fps:g} ({clip.meta['body']} body, root scale {clip.meta['root_scale']})"
    )
    return 0
