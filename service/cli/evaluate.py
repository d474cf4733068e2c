"""`s2stream evaluate`: run a checkpoint on mocap files and report the metrics.

s2stream evaluate --data ../shared/data/mocap/cmu-02 --out metrics.json --save-predictions p.npz
"""

from __future__ import annotations

import argparse
from pathlib import Path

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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from model.checkpoint import load_checkpoint
    from model.evaluate import evaluate, format_table, write_outputs
    from model.scene import load_scene

    ckpt = args.checkpoint
    if ckpt is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise ValueError(
                f"no --checkpoint given and no shipped checkpoint at {DEFAULT_CHECKPOINT}"
            )
        ckpt = DEFAULT_CHECKPOINT
    model, _ = load_checkpoint(ckpt)
    scene = load_scene(args.scene, up_axis=args.up_axis) if args.scene is not None else None
    report, results = evaluate(
        model, args.data, mode=args.mode, scene=scene, world_offset=args.world_offset,
        seed=args.seed, asf=args.asf,
    )  # fmt: skip
    report["checkpoint"] = str(ckpt)
    write_outputs(report, results, args.out, args.save_predictions, fps=model.cfg.fps)
    print(format_table(report))
    print(
        f"metrics: {args.out}"
        + (f"; predictions: {args.save_predictions}" if args.save_predictions else "")
    )
    return 0
