"""One entry point for every mocap format: `read_mocap`, plus file discovery and a summary.

clip = read_mocap("walk.bvh.gz")                 # BVH, unit guessed (or units="cm")
clip = read_mocap("02_01.amc.gz")                # CMU AMC, skeleton 02.asf beside it
clip = read_mocap("seq.npz")                     # AMASS SMPL-H
files = find_mocap_files(["data/", "x.bvh"])     # folders expanded recursively, sorted
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from model.data.amass import read_amass
from model.data.asf_amc import read_amc
from model.data.bvh import read_bvh
from model.data.mocap import MocapClip

SUFFIXES: tuple[str, ...] = (".bvh", ".bvh.gz", ".amc", ".amc.gz", ".npz")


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
) -> MocapClip:
    """Read any supported mocap file into a `MocapClip` (metres, +Y up, world globals).

    asf: the ASF skeleton for an AMC file (default: the subject's `.asf` beside it).
    units: the file's length unit ('m', 'cm', 'mm', 'in') instead of the reader's default.
    fps: the frame rate of an AMC file (which stores none; default 120 Hz). BVH and AMASS files
    carry their own rate, so giving fps= for them is an error rather than a silent override.
    """
    path = Path(path)
    kind = mocap_format(path)
    if kind is None:
        raise ValueError(f"{path}: unknown mocap file type; accepted: {', '.join(SUFFIXES)}")
    if kind != "amc" and (asf is not None or fps is not None):
        raise ValueError(f"{path}: asf= and fps= apply to .amc files only")
    if kind == "bvh":
        return read_bvh(path, units=units)
    if kind == "amc":
        return read_amc(path, asf=asf, units=units, fps=fps)
    if units not in (None, "m"):
        raise ValueError(f"{path}: AMASS files are in metres; units={units!r} does not apply")
    return read_amass(path)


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
