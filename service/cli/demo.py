"""`s2stream demo`: the main job on built-in defaults.

The live streaming service is not built yet (see the issues). Until it is, the demo runs the most
complete real path the project has, end to end on the bundled CMU walk: read the ASF/AMC file,
retarget it onto SMPL-22, synthesise the head/wrist tracker signal, and print a summary.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from model.data.clip import SmplClip
from model.data.mocap import MocapClip

ASSETS = Path(__file__).resolve().parents[2] / "assets"
DEFAULT_CLIP = ASSETS / "cmu" / "02_01.amc.gz"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the demo on built-in defaults",
        description=(
            "Run the demo. Today: import the bundled CMU walk, retarget it onto SMPL-22, "
            "synthesise its tracker signals and print a summary (the live service comes later)."
        ),
    )
    p.add_argument(
        "--clip", type=Path, default=DEFAULT_CLIP, help="mocap file (default: %(default)s)"
    )
    p.add_argument("--asf", type=Path, default=None, help="ASF skeleton for an .amc clip")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Imported here so `s2stream --help` stays fast.
    from model.data.readers import read_mocap
    from model.data.retarget import retarget
    from model.signals import tracker_features, trackers_from_fk

    print("s2stream demo: the live streaming service is not built yet; running the data path")
    print(f"  reading   {args.clip}")
    t0 = time.perf_counter()
    src = read_mocap(args.clip, asf=args.asf)
    t1 = time.perf_counter()
    print(f"  retarget  {len(src.joint_names)} source joints @ {src.fps:g} fps → SMPL-22 @ 30 fps")
    clip = retarget(src)
    t2 = time.perf_counter()
    g_rot, joints = clip.fk()
    import torch

    rot, pos = trackers_from_fk(torch.from_numpy(g_rot), torch.from_numpy(joints))
    feats = tracker_features(rot, pos, fps=clip.fps).numpy()
    t3 = time.perf_counter()
    summary = _summary(src, clip, joints, feats, (t1 - t0, t2 - t1, t3 - t2))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for key, value in summary.items():
            print(f"  {key:<28} {value}")
    return 0


def _summary(
    src: MocapClip, clip: SmplClip, joints: np.ndarray, feats: np.ndarray, times: tuple[float, ...]
) -> dict[str, object]:
    head, pelvis = joints[:, 15], joints[:, 0]
    travelled = float(np.linalg.norm(np.diff(pelvis[:, [0, 2]], axis=0), axis=1).sum())
    return {
        "source": f"{src.name} ({src.source_format}, {src.num_frames} frames, {src.fps:g} fps)",
        "smpl_frames": clip.num_frames,
        "duration_s": round(clip.num_frames / clip.fps, 2),
        "head_height_mean_m": round(float(head[:, 1].mean() - joints[:, [10, 11], 1].min()), 3),
        "pelvis_path_length_m": round(travelled, 2),
        "tracker_feature_shape": list(feats.shape),
        "tracker_feature_finite": bool(np.isfinite(feats).all()),
        "time_read_s": round(times[0], 3),
        "time_retarget_s": round(times[1], 3),
        "time_signals_s": round(times[2], 3),
    }
