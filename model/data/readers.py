"""One entry point for every mocap format: `read_mocap`, plus file discovery and a summary.

clip = read_mocap("walk.bvh.gz")                 # BVH, unit guessed (or units="cm")
clip = read_mocap("02_01.amc.gz")                # CMU AMC, skeleton 02.asf beside it
clip = read_mocap("seq.npz")                     # AMASS SMPL-H
clip = read_mocap("blender.bvh", up_axis="z")    # a Z-up file (default "auto": detected)
files = find_mocap_files(["data/", "x.bvh"])     # folders expanded recursively, sorted

Up axis: BVH and ASF/AMC are Y-up by convention, but Blender's BVH exporter and 3ds Max write
Z-up files, and converters from AMASS keep a Y-up rest pose under a Z-up root rotation. `auto`
looks at where the head is above the feet (the midpoint of the ankles; joints found by
`naming.map_joints`): in most frames of the motion (the per-axis median of the unit feet-to-head
direction is at least cos 45°), else in the rest pose (the offsets with every rotation at
identity); where neither is clear, or the joints cannot be found, the file is taken as Y-up. The
feet, not the pelvis: a hunched walk leans the torso by up to 45°, the whole body far less. A Z-up
clip is turned -90° about X (positions, global rotations and offsets), as AMASS files are.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from model.data.amass import ZUP_TO_YUP, read_amass
from model.data.asf_amc import read_amc
from model.data.bvh import read_bvh
from model.data.mocap import MocapClip
from model.data.naming import map_joints

SUFFIXES: tuple[str, ...] = (".bvh", ".bvh.gz", ".amc", ".amc.gz", ".npz")
UP_AXES: tuple[str, ...] = ("auto", "y", "z")
_UPRIGHT = float(np.cos(np.radians(45.0)))  # head over the feet within 45 deg of the axis


def mocap_format(path: Path) -> str | None:
    """'bvh', 'amc' or 'npz' from the file name (case-insensitive), None if not a mocap file."""
    name = path.name.lower()
    for suffix in SUFFIXES:
        if name.endswith(suffix):
            return suffix.split(".")[1]
    return None


def read_mocap(
    path: str | Path,
    *,
    asf: str | Path | None = None,
    units: str | None = None,
    fps: float | None = None,
    up_axis: str = "auto",
) -> MocapClip:
    """Read any supported mocap file into a `MocapClip` (metres, +Y up, world globals).

    asf: the ASF skeleton for an AMC file (default: the subject's `.asf` beside it).
    units: the file's length unit ('m', 'cm', 'mm', 'in') instead of the reader's default.
    fps: the frame rate of an AMC file (which stores none; default 120 Hz). BVH and AMASS files
    carry their own rate, so giving fps= for them is an error rather than a silent override.
    up_axis: the file's up axis, 'y' or 'z', or 'auto' to detect it (see the module docstring).
    AMASS files are Z-up by definition and always converted, so only 'auto' applies to them.
    """
    path = Path(path)
    kind = mocap_format(path)
    if kind is None:
        raise ValueError(f"{path}: unknown mocap file type; accepted: {', '.join(SUFFIXES)}")
    if kind != "amc" and (asf is not None or fps is not None):
        raise ValueError(f"{path}: asf= and fps= apply to .amc files only")
    if up_axis not in UP_AXES:
        raise ValueError(f"unknown up axis {up_axis!r}; expected one of {', '.join(UP_AXES)}")
    if kind == "bvh":
        return orient_up(read_bvh(path, units=units), up_axis)
    if kind == "amc":
        return orient_up(read_amc(path, asf=asf, units=units, fps=fps), up_axis)
    if units not in (None, "m"):
        raise ValueError(f"{path}: AMASS files are in metres; units={units!r} does not apply")
    if up_axis != "auto":
        raise ValueError(
            f"{path}: AMASS files are Z-up and always converted; up_axis does not apply"
        )
    return read_amass(path)


def orient_up(clip: MocapClip, up_axis: str = "auto") -> MocapClip:
    """The clip in the project's +Y-up frame: a Z-up clip ('z', or detected by 'auto') is turned
    -90° about X; a Y-up clip is returned as it is. meta records the file's axis and why."""
    if up_axis == "auto":
        up_axis, reason = detect_up_axis(clip)
    elif up_axis in ("y", "z"):
        reason = "given"
    else:
        raise ValueError(f"unknown up axis {up_axis!r}; expected one of {', '.join(UP_AXES)}")
    clip.meta["up_axis_reason"] = reason
    if up_axis == "y":
        clip.meta["up_axis"] = "y"
        return clip
    clip.meta["up_axis"] = "z (converted to y: -90 deg about X)"
    clip.global_positions = np.einsum("ij,tkj->tki", ZUP_TO_YUP, clip.global_positions)
    clip.global_rotations = ZUP_TO_YUP @ clip.global_rotations
    clip.offsets = clip.offsets @ ZUP_TO_YUP.T
    return clip


def detect_up_axis(clip: MocapClip) -> tuple[str, str]:
    """('y' | 'z', reason) from where the head is above the feet; see the module docstring."""
    try:
        jmap = map_joints(clip.joint_names, clip.parents, clip.offsets)
    except ValueError:
        return "y", "assumed y: no head and feet found to tell"
    head, left, right = jmap.source[15], jmap.source[7], jmap.source[8]
    assert head is not None and left is not None and right is not None  # required joints
    ankles = [left, right]
    evidence = (
        ("the motion", clip.global_positions),
        ("the rest pose", rest_positions(clip.parents, clip.offsets)[None]),
    )
    for where, points in evidence:
        rise = np.median(_unit(points[:, head] - points[:, ankles].mean(1)), axis=0)
        axis = max((1, 2), key=lambda a: float(rise[a]))
        if rise[axis] >= _UPRIGHT:
            name = "yz"[axis - 1]
            return name, f"detected {name}: the head is above the feet along +{name} in {where}"
    return "y", "assumed y: neither the motion nor the rest pose is clearly upright"


def rest_positions(parents: list[int], offsets: np.ndarray) -> np.ndarray:
    """(J, 3) joint positions with every rotation at identity: the offsets summed down the tree."""
    out = np.zeros((len(parents), 3))
    for j, p in enumerate(parents):
        out[j] = offsets[j] + (out[p] if p >= 0 else 0.0)
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def find_mocap_files(paths: Iterable[str | Path]) -> list[Path]:
    """Readable mocap files under the given files and folders (recursive), sorted, no duplicates.

    A file named explicitly must have a supported suffix; inside folders, other files are skipped.
    """
    found: set[Path] = set()
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            found.update(p for p in path.rglob("*") if p.is_file() and mocap_format(p))
        elif path.is_file():
            if mocap_format(path) is None:
                raise ValueError(
                    f"{path}: unknown mocap file type; accepted: {', '.join(SUFFIXES)}"
                )
            found.add(path)
        else:
            raise ValueError(f"{path}: no such file or folder")
    return sorted(found)


def inspect_summary(clip: MocapClip) -> dict[str, Any]:
    """JSON-ready facts about a clip, for `s2stream data inspect`."""
    first = clip.global_positions[0] if clip.num_frames else np.zeros((len(clip.parents), 3))
    return {
        "name": clip.name,
        "format": clip.source_format,
        "file": clip.meta.get("file", ""),
        "frames": clip.num_frames,
        "fps": clip.fps,
        "duration_s": round(clip.duration_s, 4),
        "units_guess": clip.units_guess,
        "num_joints": len(clip.joint_names),
        "joints": [
            {"name": name, "parent": clip.joint_names[p] if p >= 0 else None, "parent_index": p}
            for name, p in zip(clip.joint_names, clip.parents, strict=True)
        ],
        # Vertical extent of the first frame: a quick check that the unit guess is sane.
        "first_frame_height_m": round(float(np.ptp(first[:, 1])), 4),
        "meta": dict(clip.meta),
    }
