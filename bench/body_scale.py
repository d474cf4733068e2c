"""The body-size table: users of other sizes, with the model told their size or not.

For each S (default 0.88, 1.0, 1.12) the ground truth of each clip is drawn on the ×S skeleton
(`model.evaluate.scaled`: bones and root about the floor, feet on it), and the model runs at the
service settings (stride 1, K 1, no guidance) told S four ways (`--assume`): the true S, S from
a T-pose calibration of the ×S body, the online estimate (`model.body_scale.StatureEstimator`,
with its error against the true S), and nothing (S = 1). MPJPE, MPJRE, Lower PE and penetration
come from the published poses.

`--reference` measures instead the estimator's standing head height over the rest head height on
training clips (never validation or cross-domain ones): the `STANCE_RATIO` the estimator divides
by.

    python -m bench.body_scale --data ../shared/data/mocap/bandai-namco-1 \
        ../shared/data/mocap/bandai-namco-2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from model.body_scale import STANCE_RATIO, StatureEstimator, rest_head_height
from model.checkpoint import load_checkpoint
from model.data.readers import find_mocap_files
from model.eval_batch import InferenceSettings, apply
from model.evaluate import (
    ASSUME_SCALES,
    GroundTruth,
    evaluate_clips,
    ground_floor,
    load_ground_truth,
    scaled,
    summarize,
    val_files,
)

ROOT = Path(__file__).resolve().parents[1]
SERVICE = InferenceSettings(stride=1, steps=1, guidance=False)
KEYS = ("mpjpe_mm", "mpjre_deg", "lower_pe_mm", "penetration_pct")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def estimate(gt: GroundTruth, floor: float, fps: float) -> tuple[float | None, bool]:
    """Where the sampler's estimator ends on this clip (the same inputs: the head tracker's
    height above the floor, frame by frame), and whether it froze."""
    est = StatureEstimator(fps)
    for y in gt.tracker_pos[:, 0, 1]:
        est.add(float(y) - floor)
    return est.value, est.frozen


def reference(args: argparse.Namespace, val: set[str]) -> dict[str, object]:
    """The estimator's raw ratio (standing head height / rest head height) on training clips."""
    files = [f for f in find_mocap_files(args.data) if f.name.split(".")[0] not in val]
    rng = np.random.default_rng(0)
    pick = sorted(rng.choice(len(files), size=min(args.reference_clips, len(files)), replace=False))
    ratios = []
    for i in pick:
        gt = load_ground_truth(files[i])
        s, frozen = estimate(gt, ground_floor(gt, None), 30.0)
        if frozen and s is not None:
            ratios.append(s * STANCE_RATIO)  # undo the division: the raw height ratio
    r = np.array(ratios)
    return {
        "clips": len(pick),
        "frozen": len(r),
        "rest_head_height_m": rest_head_height(),
        "ratio_median": float(np.median(r)),
        "ratio_p10_p90": [float(np.percentile(r, 10)), float(np.percentile(r, 90))],
        "stance_ratio_in_code": STANCE_RATIO,
    }


def table(args: argparse.Namespace, model: object, val_clips: list[str]) -> dict[str, object]:
    files = val_files(args.data, val_clips)[:: max(1, len(val_clips) // args.clips)][: args.clips]
    clips = [load_ground_truth(f) for f in files]
    _log(f"[body] {len(clips)} validation clips, {sum(c.num_frames for c in clips)} frames")
    rows: list[dict[str, object]] = []
    for s in args.scales:
        for assume in args.assume:
            t0 = time.monotonic()
            res = evaluate_clips(
                model,  # type: ignore[arg-type]
                clips,
                settings=SERVICE,
                batch=args.batch,
                body_scale=s,
                assume_scale=assume,
            )
            overall = summarize(res)["overall"]
            assert isinstance(overall, dict)
            row: dict[str, object] = {"scale": s, "assume": assume}
            row.update({k: round(float(overall[k]), 2) for k in KEYS})
            if assume == "estimated":
                est = [estimate(scaled(g, s, ground_floor(g, None)), ground_floor(g, None), 30.0)
                       for g in clips]  # fmt: skip
                got = np.array([1.0 if e is None else e for e, _ in est])  # none: S = 1
                row["estimate_median"] = round(float(np.median(got)), 4)
                row["estimate_abs_error_median"] = round(float(np.median(abs(got - s))), 4)
                row["estimate_abs_error_max"] = round(float(np.max(abs(got - s))), 4)
                row["estimate_frozen_clips"] = sum(f for _, f in est)
            rows.append(row)
            _log(f"[body] S {s} {assume}: {row} ({time.monotonic() - t0:.0f} s)")
    return {"clips": [c.name for c in clips], "rows": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, default=ROOT / "checkpoints" / "s2fusion.pt")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="the Bandai folders")
    p.add_argument("--clips", type=int, default=20, help="validation clips (evenly picked)")
    p.add_argument("--scales", type=float, nargs="+", default=[0.88, 1.0, 1.12])
    p.add_argument("--assume", nargs="+", choices=ASSUME_SCALES, default=list(ASSUME_SCALES))
    p.add_argument("--batch", type=int, default=20)
    p.add_argument("--reference", action="store_true", help="measure STANCE_RATIO instead")
    p.add_argument("--reference-clips", type=int, default=200)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "body_scale.json")
    args = p.parse_args(argv)
    model, meta = load_checkpoint(args.checkpoint)
    apply(model, SERVICE)
    val_clips = list(meta.get("data", {}).get("val_clips", []))
    if not val_clips:
        raise SystemExit(f"{args.checkpoint}: no data.val_clips recorded")
    t0 = time.monotonic()
    body = reference(args, set(val_clips)) if args.reference else table(args, model, val_clips)
    out = {
        "checkpoint": str(args.checkpoint.name),
        "settings": {"stride": 1, "steps": 1, "guidance": False},
        "load_average": list(os.getloadavg()),
        "seconds": round(time.monotonic() - t0, 1),
        **body,
    }
    if args.reference:
        args.out = args.out.with_name("body_scale_reference.json")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
