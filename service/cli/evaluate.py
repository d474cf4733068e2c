"""`s2stream evaluate`: run a checkpoint on mocap files and report the metrics.

s2stream evaluate --data ../shared/data/mocap/cmu-02 --out metrics.json --save-predictions p.npz
s2stream evaluate --split val --checkpoint c.pt --data .../bandai-namco-1 .../bandai-namco-2 \
    --out val.json --set use_prior=false --set guidance.phase=on --stride 30
"""

from __future__ import annotations

import argparse
from pathlib import Path

from model.config import SamplerConfig, setting_keys

SET_KEYS = ", ".join(setting_keys(SamplerConfig()))

# The shipped checkpoint (used when --checkpoint is not given).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "s2fusion.pt"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate a checkpoint on mocap files (metrics JSON, optional predictions)",
        description="For each mocap file: retarget to SMPL-22 (ground truth), take its head and "
        "wrist poses as trackers, run the model through the streaming (default) or offline "
        "sampler, and compute MPJRE, MPJPE, MPJVE, jitter, foot skating, hand/upper/lower PE, "
        "penetration and window-seam jump. Without --scene the scene is the capture's ground "
        "plane plus seeded furniture clear of the motion.",
    )
    p.add_argument(
        "--data", type=Path, nargs="+", required=True, help="mocap files or folders (recursive)"
    )
    p.add_argument("--asf", type=Path, default=None, help="ASF skeleton for .amc files")
    p.add_argument(
        "--scene",
        type=Path,
        default=None,
        help="scene mesh or point cloud (glb/obj/ply/npz), in the motion's world frame "
        "(default: ground plane + seeded furniture synthesized around each motion)",
    )
    p.add_argument("--up-axis", choices=("y", "z"), default="y", help="the scene file's up axis")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="model checkpoint (default: the shipped checkpoints/s2fusion.pt)",
    )
    p.add_argument(
        "--mode",
        choices=("streaming", "offline"),
        default="streaming",
        help="streaming: the service's sampler (publish every config stride frames, published "
        "frames kept by inpainting); offline: the same sampler, one pass per window of N frames",
    )
    p.add_argument("--out", type=Path, required=True, help="metrics JSON to write")
    p.add_argument(
        "--save-predictions", type=Path, default=None, metavar="NPZ", help="predictions .npz"
    )
    p.add_argument(
        "--world-offset",
        type=float,
        default=0.0,
        metavar="METRES",
        help="lift motion and scene together by this much (scene-awareness check, e.g. 0.3)",
    )
    p.add_argument("--seed", type=int, default=0, help="sampler and scene seed (default: 0)")
    p.add_argument(
        "--body-scale",
        type=float,
        default=1.0,
        metavar="S",
        help="ground truth on the ×S skeleton: bones and root translation scaled about the floor, "
        "feet still on it (default 1: the clip as retargeted)",
    )
    p.add_argument(
        "--assume-scale",
        choices=("true", "calibrated", "estimated", "none"),
        default="estimated",
        help="what the model is told of the user's size: true (S itself, as a session's create "
        "body), calibrated (measured by a T-pose calibration of the ×S body), estimated (the "
        "online estimate from the standing head height, as the service does by default), none "
        "(S = 1); default: estimated",
    )
    p.add_argument(
        "--split",
        choices=("val",),
        default=None,
        help="val: only the checkpoint's own validation clips (data.val_clips), found under --data",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"a sampler setting over the checkpoint's own (repeatable); keys: {SET_KEYS}",
    )
    p.add_argument("--stride", type=int, default=None, help="frames per window run (streaming)")
    p.add_argument("--steps", type=int, default=None, help="diffusion sampling steps K")
    p.add_argument("--no-guidance", action="store_true", help="turn both guidance losses off")
    p.add_argument(
        "--batch", type=int, default=32, help="windows of different clips per forward pass"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from model.checkpoint import load_checkpoint
    from model.config import parse_pairs
    from model.eval_batch import InferenceSettings, apply
    from model.evaluate import evaluate, format_table, val_files, write_outputs
    from model.scene import load_scene

    ckpt = args.checkpoint
    if ckpt is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise ValueError(
                f"no --checkpoint given and no shipped checkpoint at {DEFAULT_CHECKPOINT}"
            )
        ckpt = DEFAULT_CHECKPOINT
    settings = InferenceSettings(
        stride=args.stride,
        steps=args.steps,
        guidance=not args.no_guidance,
        overrides=parse_pairs(args.overrides),
    )
    model, meta = load_checkpoint(ckpt)
    apply(model, settings)
    data = args.data
    if args.split == "val":
        val_clips = meta.get("data", {}).get("val_clips")
        if not val_clips:
            raise ValueError(f"{ckpt}: the checkpoint records no data.val_clips")
        data = val_files(args.data, list(val_clips))
        print(f"split val: found all {len(data)} validation clips of {ckpt.name}")
    scene = load_scene(args.scene, up_axis=args.up_axis) if args.scene is not None else None
    report, results = evaluate(
        model, data, mode=args.mode, settings=settings, scene=scene,
        world_offset=args.world_offset, seed=args.seed, asf=args.asf, batch=args.batch,
        body_scale=args.body_scale, assume_scale=args.assume_scale,
    )  # fmt: skip
    report["checkpoint"] = str(ckpt)
    if args.split is not None:
        report["split"] = args.split
    write_outputs(report, results, args.out, args.save_predictions, fps=model.cfg.fps)
    print(format_table(report))
    print(
        f"metrics: {args.out}"
        + (f"; predictions: {args.save_predictions}" if args.save_predictions else "")
    )
    return 0
