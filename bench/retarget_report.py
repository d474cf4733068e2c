"""Retargeting quality over the whole mocap corpus: one JSON object on stdout, progress on stderr.

    .venv/bin/python bench/retarget_report.py [--root /work/shared/data/mocap] [--limit N]

Each clip goes through the project's path (`read_mocap` -> `retarget`, 30 fps) and is compared
with the source joints from a SEPARATE minimal parse + forward kinematics written here (BVH and
ASF/AMC, Euler angles through scipy), so a reader or retargeter bug cannot hide itself.

Per dataset:
- bone_angle_deg: angle between each SMPL limb bone (hip->knee, knee->ankle, shoulder->elbow,
  elbow->wrist, both sides, and neck->head) and the source's bone; median / p95 / max over all
  frames and bones. Targets: median <= 3, p95 <= 8.
- side_ok_frac: frames where each SMPL wrist and ankle is nearer the source's same-side joint than
  the other side's (source scaled about its pelvis to the SMPL body's size: legs + pelvis-to-head
  length). Target >= 0.99.
  side_ok_frac_pairwise: the same with pairings: SMPL left/right matched to the source's left/right
  is closer (sum of both distances) than the crossed pairing; immune to shifts common to both
  joints (CMU's longer legs and wider hips). side_by_joint: both tests for wrists and ankles apart,
  and the nearest test over the frames where the source's two joints are >= 10 cm apart. With
  hands clasped or crossed (Bandai's bows, "old" walks with hands behind the back, two-handed
  slashes), the SMPL body's wider shoulders (35 cm vs Bandai's 24 cm, scaled) move each wrist by
  more than the gap between the source's hands: nearest-joint then measures proportions, not swaps.
- upright_frac: frames of standing clips with head above pelvis above both ankles. Standing clips:
  every clip whose name has none of lie, lying, crawl, roll, sit, floor, getup, kneel (all clips of
  these three datasets qualify). Target >= 0.99.
- tracker_offset_spread_deg: per clip and tracker (head, wrists), the offsets R_src^T R_smpl over
  frames and their angle from their mean; median / p95 / max over all frames. Target: median <= 2.

Beside the corpus, "fixtures": the synthetic BVH files of the skeleton conventions users export
(tests/model/data/conventions.py: CMU's two BVH flavours, Mixamo, LAFAN1, Rokoko, Blender Rigify,
SlimeVR, a Z-up file), each through the same path: map_found (the joint map is the expected one;
otherwise map_differences lists SMPL joint -> [found, expected]), the up axis read, error (when
the path failed), bone_angle_deg (every SMPL bone that follows one source bone, against the
fixture's own FK; target p95 <= 3) and tracker_offset_spread_deg (largest, head and wrists).
"""

from __future__ import annotations

import argparse
import gzip
import itertools
import json
import re
import sys
import time
from dataclasses import dataclass
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script: the repository's packages (and tests) first
    sys.path.insert(0, str(REPO))

DATASETS = ("bandai-namco-1", "bandai-namco-2", "cmu-02")
NOT_STANDING = ("lie", "lying", "crawl", "roll", "sit", "floor", "getup", "kneel")
# SMPL joint -> source joint, per skeleton family (hard-coded on purpose: independent of naming.py).
SOURCE_JOINTS = {
    "bandai": {
        "pelvis": "Hips", "neck": "Neck", "head": "Head", "spine3": "Chest",
        **{f"{s}_{j}": f"{b}_{s[0].upper()}" for s in ("left", "right") for j, b in (
            ("collar", "Shoulder"),
            ("hip", "UpperLeg"), ("knee", "LowerLeg"), ("ankle", "Foot"),
            ("shoulder", "UpperArm"), ("elbow", "LowerArm"), ("wrist", "Hand"))},
    },
    "cmu": {
        "pelvis": "root", "neck": "lowerneck", "head": "head", "spine3": "thorax",
        **{f"{s}_{j}": f"{s[0]}{b}" for s in ("left", "right") for j, b in (
            ("collar", "clavicle"),
            ("hip", "femur"), ("knee", "tibia"), ("ankle", "foot"),
            ("shoulder", "humerus"), ("elbow", "radius"), ("wrist", "wrist"))},
    },
}  # fmt: skip
BONES = [(f"{s}_{a}", f"{s}_{b}") for s in ("left", "right")
         for a, b in (("hip", "knee"), ("knee", "ankle"), ("shoulder", "elbow"),
                      ("elbow", "wrist"))] + [("neck", "head")]  # fmt: skip
TRACKERS = ("head", "left_wrist", "right_wrist")
APART_M = 0.10
SIDE_KEYS = [
    f"{j}_{k}" for j in ("wrist", "ankle") for k in ("nearest", "pairwise", "apart", "per_bone")
]


# --- minimal independent readers: source joint positions (m) and rotations per frame -----------


@dataclass
class SourceMotion:
    positions: dict[str, np.ndarray]  # name -> (T, 3) metres
    rotations: dict[str, np.ndarray]  # name -> (T, 3, 3)
    fps: float


def _open(path: Path) -> str:
    if path.name.endswith(".gz"):
        with gzip.open(path, "rt") as f:
            return f.read()
    return path.read_text()


def bvh_motion(path: Path, metres_per_unit: float = 0.01) -> SourceMotion:
    """Tiny BVH FK: OFFSET + position channels, intrinsic Euler rotations in channel order."""
    head, motion = _open(path).split("MOTION", 1)
    tokens = head.replace("{", " { ").replace("}", " } ").split()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i, pending_end = 0, False
    while i < len(tokens):
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            i += 2
        elif tok == "End":
            pending_end = True
            i += 2
        elif tok == "{":
            stack.append(-2 if pending_end else len(names) - 1)
            i += 1
        elif tok == "}":
            stack.pop()
            pending_end = False
            i += 1
        elif tok == "OFFSET":
            if not pending_end:
                offsets.append(np.array([float(v) for v in tokens[i + 1 : i + 4]]))
            i += 4
        elif tok == "CHANNELS":
            n = int(tokens[i + 1])
            channels.append(tokens[i + 2 : i + 2 + n])
            i += 2 + n
        else:
            i += 1
    lines = motion.strip().splitlines()
    frame_time = float(lines[1].split(":")[1])
    data = np.array([ln.split() for ln in lines[2:] if ln.strip()], dtype=np.float64)
    t = data.shape[0]
    pos: dict[str, np.ndarray] = {}
    rots: dict[str, np.ndarray] = {}
    col = 0
    for j, name in enumerate(names):
        trans = np.tile(offsets[j], (t, 1))
        axes, cols = "", []
        for ch in channels[j]:
            if ch.endswith("position"):
                trans[:, "XYZ".index(ch[0])] = data[:, col]
            else:
                axes += ch[0]
                cols.append(col)
            col += 1
        local = Rotation.from_euler(axes, data[:, cols], degrees=True).as_matrix()
        if parents[j] < 0:
            pos[name], rots[name] = trans, local
        else:
            pr = rots[names[parents[j]]]
            pos[name] = pos[names[parents[j]]] + np.einsum("tij,tj->ti", pr, trans)
            rots[name] = pr @ local
    return SourceMotion(
        {k: v * metres_per_unit for k, v in pos.items()}, rots, round(1.0 / frame_time, 3)
    )


def asf_amc_motion(asf: Path, amc: Path, fps: float = 120.0) -> SourceMotion:
    """Tiny Acclaim FK: G = G_parent C M C^-1 (fixed-axis XYZ Euler); bone end = start + G d l."""
    text = _open(asf)
    unit = re.search(r"length\s+([\d.]+)", text)
    scale = 0.0254 / float(unit.group(1) if unit else 1.0)  # ASF: one unit = 1/L inch
    bones: dict[str, dict[str, Any]] = {}
    for block in re.findall(
        r"begin(.*?)end", text.split(":bonedata")[1].split(":hierarchy")[0], re.S
    ):
        f = {ln.split()[0]: ln.split()[1:] for ln in block.strip().splitlines() if ln.split()}
        axis = np.array(f["axis"][:3], float)
        bones[f["name"][0]] = {
            "dir": np.array(f["direction"][:3], float) * float(f["length"][0]),
            "C": Rotation.from_euler("xyz", axis, degrees=True).as_matrix(),
            "dof": f.get("dof", []),
        }
    parent: dict[str, str] = {}
    for ln in text.split(":hierarchy")[1].split("begin")[1].split("end")[0].strip().splitlines():
        first, *kids = ln.split()
        parent.update({k: first for k in kids})
    frames: list[dict[str, list[float]]] = []
    for ln in _open(amc).splitlines():
        parts = ln.split()
        if not parts or parts[0].startswith(("#", ":")):
            continue
        if len(parts) == 1 and parts[0].isdigit():
            frames.append({})
        elif frames:
            frames[-1][parts[0]] = [float(v) for v in parts[1:]]
    t = len(frames)
    root = np.array([fr["root"] for fr in frames])
    start: dict[str, np.ndarray] = {"root": root[:, :3] * scale}
    end: dict[str, np.ndarray] = {"root": start["root"]}
    orient = re.search(r"orientation\s+(\S+)\s+(\S+)\s+(\S+)", text.split(":bonedata")[0])
    angles0 = [float(v) for v in orient.groups()] if orient else [0.0, 0.0, 0.0]
    c_root = Rotation.from_euler("xyz", angles0, degrees=True).as_matrix()
    m_root = Rotation.from_euler("xyz", root[:, 3:6], degrees=True).as_matrix()
    rots = {"root": c_root @ m_root @ c_root.T}
    order = ["root"]
    while len(order) < len(bones) + 1:  # parents before children
        order += [b for b in bones if b not in order and parent[b] in order]
    for b in order[1:]:
        bone, p = bones[b], parent[b]
        angles = np.zeros((t, 3))
        for k, d in enumerate(bone["dof"]):
            angles[:, "xyz".index(d[1])] = [fr[b][k] for fr in frames]
        m = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        rots[b] = rots[p] @ bone["C"] @ m @ bone["C"].T
        start[b] = end[p]
        end[b] = start[b] + np.einsum("tij,j->ti", rots[b], bone["dir"] * scale)
    return SourceMotion(start, rots, fps)


# --- per-clip comparison -------------------------------------------------------------------------


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between directions via atan2 (precise near 0, unlike arccos)."""
    a, b = _unit(a), _unit(b)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def _spread_deg(offsets: np.ndarray) -> np.ndarray:
    """Angle of each offset from their chordal mean rotation."""
    u, _, vt = np.linalg.svd(offsets.mean(0))
    mean = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    rel = np.swapaxes(offsets, -1, -2) @ mean
    return np.degrees(Rotation.from_matrix(rel).magnitude())


def evaluate_clip(job: tuple[str, str, str | None]) -> dict[str, Any]:
    from model.data.readers import read_mocap
    from model.data.retarget import retarget
    from model.skeleton import JOINT_INDEX

    dataset, path_s, asf_s = job
    path = Path(path_s)
    try:
        family = "cmu" if asf_s else "bandai"
        src = asf_amc_motion(Path(asf_s), path) if asf_s else bvh_motion(path)
        clip = retarget(read_mocap(path, asf=Path(asf_s) if asf_s else None))
        g, p = clip.fk()
        ratio = src.fps / clip.fps
        step = round(ratio)
        if abs(ratio - step) > 1e-6:
            raise ValueError(f"source rate {src.fps} is not a multiple of {clip.fps}")
        names = SOURCE_JOINTS[family]
        n = clip.num_frames
        sp = {k: src.positions[v][::step][:n] for k, v in names.items()}
        sr = {k: src.rotations[names[k]][::step][:n] for k in TRACKERS}
        smpl = {k: p[:, JOINT_INDEX[k]] for k in names}
        angles = np.stack([_angle_deg(smpl[b] - smpl[a], sp[b] - sp[a]) for a, b in BONES], 1)
        # Scale the source about its pelvis to the SMPL body's size (legs + pelvis-to-head).
        length = ("left_hip", "left_knee"), ("left_knee", "left_ankle"), ("pelvis", "head")
        s_len = sum(np.linalg.norm(sp[b] - sp[a], axis=-1).mean() for a, b in length)
        m_len = sum(np.linalg.norm(smpl[b] - smpl[a], axis=-1).mean() for a, b in length)
        rel = {k: (sp[k] - sp["pelvis"]) * (m_len / s_len) + smpl["pelvis"] for k in sp}
        per_bone = _per_bone_scaled(sp, smpl)
        side: dict[str, np.ndarray] = {}
        for j in ("wrist", "ankle"):
            ql, qr, sl, sr_ = (smpl[f"left_{j}"], smpl[f"right_{j}"], rel[f"left_{j}"],
                               rel[f"right_{j}"])  # fmt: skip
            bl, br = per_bone[f"left_{j}"], per_bone[f"right_{j}"]
            side[f"{j}_per_bone"] = (
                np.linalg.norm(ql - bl, axis=-1) < np.linalg.norm(ql - br, axis=-1)
            ) & (np.linalg.norm(qr - br, axis=-1) < np.linalg.norm(qr - bl, axis=-1))
            pairs = [
                (a, qa, b, sb)
                for a, qa in (("l", ql), ("r", qr))
                for b, sb in (("l", sl), ("r", sr_))
            ]
            d = {(a, b): np.linalg.norm(qa - sb, axis=-1) for a, qa, b, sb in pairs}
            side[f"{j}_nearest"] = (d["l", "l"] < d["l", "r"]) & (d["r", "r"] < d["r", "l"])
            side[f"{j}_pairwise"] = d["l", "l"] + d["r", "r"] < d["l", "r"] + d["r", "l"]
            side[f"{j}_apart"] = np.linalg.norm(sl - sr_, axis=-1) >= APART_M
        standing = not any(w in path.name.lower() for w in NOT_STANDING)
        y = {k: smpl[k][:, 1] for k in ("head", "pelvis", "left_ankle", "right_ankle")}
        upright = (y["head"] > y["pelvis"]) & (
            y["pelvis"] > np.maximum(y["left_ankle"], y["right_ankle"])
        )
        spread = [
            _spread_deg(np.swapaxes(sr[k], -1, -2) @ g[:, JOINT_INDEX[k]]) for k in TRACKERS
        ]  # fmt: skip
        return {
            "dataset": dataset, "clip": path.name, "ok": True, "frames": n,
            "angles": angles, "side": side,
            "upright": upright if standing else None,
            "spread": np.concatenate(spread),
        }  # fmt: skip
    except Exception as exc:  # a failing clip is reported, not fatal to the report
        return {"dataset": dataset, "clip": path.name, "ok": False, "error": repr(exc)[:300]}


def _per_bone_scaled(
    sp: dict[str, np.ndarray], smpl: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Source limbs rebuilt with the SMPL body's segment lengths, from the SMPL pelvis.

    Each source segment (pelvis->hip->knee->ankle, pelvis->chest->collar->shoulder->elbow->wrist)
    keeps the source's direction and takes the SMPL segment's mean length, so proportions (35 cm vs
    24 cm shoulders, CMU's longer legs) no longer decide which side is nearer; a swapped side still
    does. Collars that start at one point on both sides (CMU's clavicles) carry no side: skipped.
    """
    out = {"pelvis": smpl["pelvis"]}
    gap = np.linalg.norm(sp["left_collar"] - sp["right_collar"], axis=-1).mean()
    limb = (
        ("collar", "shoulder", "elbow", "wrist") if gap >= 0.02 else ("shoulder", "elbow", "wrist")
    )
    for s in ("left", "right"):
        legs = ["pelvis", f"{s}_hip", f"{s}_knee", f"{s}_ankle"]
        arms = ["pelvis", "spine3"] + [f"{s}_{c}" for c in limb]
        for names in (legs, arms):
            for a, b in itertools.pairwise(names):
                length = np.linalg.norm(smpl[b] - smpl[a], axis=-1).mean()
                out[b] = out[a] + _unit(sp[b] - sp[a]) * length
    return out


# --- the conventions' fixtures ---------------------------------------------------------------


def fixtures_report() -> dict[str, Any]:
    """Each convention's fixture through read_mocap -> retarget (see the module docstring)."""
    import tempfile

    from tests.model.data.conventions import CONVENTIONS, evaluate

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as folder:
        for c in CONVENTIONS:
            try:
                o = evaluate(c, Path(folder))
            except Exception as exc:  # a failing convention is reported, not fatal
                out[c.name] = {"map_found": False, "error": repr(exc)[:300], "notes": c.notes}
                continue
            diff = {k: [o.joint_map.get(k), v] for k, v in c.expected.items()
                    if o.joint_map.get(k) != v}  # fmt: skip
            angles = np.concatenate(list(o.bone_deg.values()))
            out[c.name] = {
                "map_found": not diff,
                **({"map_differences": diff} if diff else {}),
                "up_axis": o.up_axis,
                "bones_checked": len(o.bone_deg),
                "bone_angle_deg": _stats(angles),
                "tracker_offset_spread_deg": float(f"{o.tracker_spread_deg:.4g}"),
                "notes": c.notes,
            }
    return out


# --- driver ------------------------------------------------------------------------------------


def jobs(root: Path, limit: int | None) -> list[tuple[str, str, str | None]]:
    out: list[tuple[str, str, str | None]] = []
    for ds in DATASETS:
        folder = root / ds
        if ds.startswith("cmu"):
            asf = next(iter(sorted(folder.glob("*.asf"))), None)
            files = sorted(folder.glob("*.amc.gz")) + sorted(folder.glob("*.amc"))
            items = [(ds, str(f), str(asf) if asf else None) for f in files]
        else:
            items = [(ds, str(f), None) for f in sorted((folder / "bvh").glob("*.bvh*"))]
        out += items[:limit] if limit else items
    return out


def _stats(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {}
    q = np.percentile(values, [50, 95])
    return {"median": float(f"{q[0]:.4g}"), "p95": float(f"{q[1]:.4g}"),
            "max": float(f"{values.max():.4g}"), "n": int(values.size)}  # fmt: skip


def _frac(mask: np.ndarray) -> float | None:
    return round(float(mask.mean()), 6) if mask.size else None


def _clip_side(r: dict[str, Any]) -> float:
    return float(_frac(r["side"]["wrist_nearest"] & r["side"]["ankle_nearest"]) or 0.0)


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    report: dict[str, Any] = {}
    for ds in DATASETS:
        rs = [r for r in results if r["dataset"] == ds]
        ok = [r for r in rs if r["ok"]]
        if not rs:
            continue
        angles = np.concatenate([r["angles"] for r in ok]) if ok else np.zeros((0, len(BONES)))
        side = {k: np.concatenate([r["side"][k] for r in ok]) for k in SIDE_KEYS} if ok else {}
        up = [r["upright"] for r in ok if r["upright"] is not None]
        upright = np.concatenate(up) if up else np.zeros(0, bool)
        spread = np.concatenate([r["spread"] for r in ok]) if ok else np.zeros(0)
        per_bone = {f"{a}->{b}": _stats(angles[:, k]) for k, (a, b) in enumerate(BONES)}
        report[ds] = {
            "clips": len(rs), "processed": len(ok), "frames_30hz": int(angles.shape[0]),
            "failures": [{"clip": r["clip"], "error": r["error"]} for r in rs if not r["ok"]][:10],
            "bone_angle_deg": _stats(angles.reshape(-1)), "bone_angle_deg_by_bone": per_bone,
            "side_ok_frac": _frac(side["wrist_nearest"] & side["ankle_nearest"]) if ok else None,
            "side_ok_frac_per_bone": _frac(side["wrist_per_bone"] & side["ankle_per_bone"])
            if ok
            else None,
            "side_ok_frac_pairwise": _frac(side["wrist_pairwise"] & side["ankle_pairwise"])
                                     if ok else None,
            "side_by_joint": {j: {
                "nearest": _frac(side[f"{j}_nearest"]), "pairwise": _frac(side[f"{j}_pairwise"]),
                "apart_frac": _frac(side[f"{j}_apart"]),
                "nearest_when_apart": _frac(side[f"{j}_nearest"][side[f"{j}_apart"]]),
            } for j in ("wrist", "ankle")} if ok else {},
            "standing_clips": len(up),
            "upright_frac": round(float(upright.mean()), 6) if upright.size else None,
            "tracker_offset_spread_deg": _stats(spread),
            "worst_side_clips": sorted((_clip_side(r), r["clip"]) for r in ok)[:5],
            "worst_bone_clips": sorted(((round(float(np.percentile(r["angles"], 95)), 3), r["clip"])
                                        for r in ok), reverse=True)[:3],
        }  # fmt: skip
    return report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("/work/shared/data/mocap"))
    ap.add_argument("--limit", type=int, default=None, help="at most N clips per dataset")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    todo = jobs(args.root, args.limit)
    t0 = time.perf_counter()
    results = []
    with Pool(args.workers) as pool:
        for i, r in enumerate(pool.imap_unordered(evaluate_clip, todo, chunksize=4), 1):
            results.append(r)
            if i % 50 == 0 or i == len(todo):
                print(f"{i}/{len(todo)} clips, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    out = {
        "root": str(args.root),
        "limit": args.limit,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    out.update(summarise(results))
    out["fixtures"] = fixtures_report()
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
