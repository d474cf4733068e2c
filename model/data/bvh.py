"""BVH reader (plain or gzip): hierarchy, motion and vectorised forward kinematics → `MocapClip`.

Conventions handled here:
- Any channel order per joint. Rotation channels are intrinsic in the listed order:
  R = R_first @ R_second @ R_third (degrees).
- Position channels may appear on any joint; each one replaces that component of the joint's OFFSET
  for the frame (a joint with only `Yposition` keeps its X and Z offsets). `MocapClip.offsets` are
  the OFFSETs as written, so for such joints they may not be the real link (Bandai's `Hips` OFFSET
  is a placement); the global positions always use the channel values.
- End Sites are parsed and counted but are not joints.
- BVH is Y-up right-handed by convention, so only the length unit is converted here. The unit is
  `units=` when given, otherwise guessed from the skeleton's span (see `guess_units`). Z-up files
  (Blender's exporter, 3ds Max) are detected and turned by `model.data.readers.read_mocap`.

Speed: the motion numbers are parsed by numpy in one call; FK loops over joints only, each step
vectorised over all frames.
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model import rotations_np as rot
from model.data.mocap import MocapClip

# Metres per file unit for the accepted `units=` values.
LENGTH_UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
_AXES = {"x": 0, "y": 1, "z": 2}


def read_text(path: Path) -> str:
    """Whole file as text; `.gz` is decompressed. Errors name the file."""
    try:
        if path.name.lower().endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8", errors="replace") as fh:
                return fh.read()
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except (OSError, EOFError) as exc:  # BadGzipFile is an OSError; a cut gzip raises EOFError
        raise ValueError(f"{path}: cannot read: {exc}") from None


@dataclass
class BvhJoint:
    """One joint: OFFSET (file units) and its channels as (kind 'p'|'r', axis 0-2, column)."""

    name: str
    parent: int
    offset: np.ndarray
    channels: list[tuple[str, int, int]]


class _Tokens:
    """Whitespace tokens of the hierarchy with their 1-based line numbers."""

    def __init__(self, lines: list[str], source: str) -> None:
        self.source = source
        self.items: list[tuple[str, int]] = []
        for i, line in enumerate(lines):
            spaced = line.replace("{", " { ").replace("}", " } ")
            self.items.extend((tok, i + 1) for tok in spaced.split())
        self.pos = 0

    def fail(self, msg: str, line: int | None = None) -> ValueError:
        if line is None:
            line = self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 1
        return ValueError(f"{self.source}:{line}: {msg}")

    def peek(self) -> str:
        return self.items[self.pos][0] if self.pos < len(self.items) else ""

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise self.fail(f"file ends inside the HIERARCHY; expected {what}", last)
        self.pos += 1
        return self.items[self.pos - 1]

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.upper() != word.upper():
            raise self.fail(f"expected {word!r}, got {tok!r}", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.fail(f"expected a number for {what}, got {tok!r}", line) from None
        if not np.isfinite(value):
            raise self.fail(f"non-finite {what}: {tok!r}", line)
        return value


@dataclass
class BvhHierarchy:
    joints: list[BvhJoint]
    num_channels: int
    end_sites: int
    motion_line: int  # 0-based index of the MOTION line


def parse_hierarchy(lines: list[str], source: str) -> BvhHierarchy:
    motion = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if motion is None:
        raise ValueError(f"{source}:{len(lines)}: no MOTION section (truncated file?)")
    toks = _Tokens(lines[:motion], source)
    toks.expect("HIERARCHY")
    toks.expect("ROOT")
    h = BvhHierarchy(joints=[], num_channels=0, end_sites=0, motion_line=motion)
    _parse_joint(toks, h, parent=-1)
    if toks.pos < len(toks.items):
        tok, line = toks.items[toks.pos]
        if tok.upper() == "ROOT":
            raise toks.fail("a second ROOT: only one skeleton per file is supported", line)
        raise toks.fail(f"unexpected {tok!r} after the root joint's closing brace", line)
    return h


def _parse_joint(toks: _Tokens, h: BvhHierarchy, parent: int) -> None:
    name, line = toks.next("a joint name")
    if name in ("{", "}"):
        raise toks.fail(f"expected a joint name, got {name!r}", line)
    if any(j.name == name for j in h.joints):
        raise toks.fail(f"duplicate joint name {name!r}", line)
    index = len(h.joints)
    joint = BvhJoint(name=name, parent=parent, offset=np.zeros(3), channels=[])
    h.joints.append(joint)
    toks.expect("{")
    has_offset = False
    while True:
        tok, line = toks.next("OFFSET, CHANNELS, JOINT, End Site or '}'")
        word = tok.upper()
        if word == "OFFSET":
            joint.offset = np.array([toks.number("OFFSET") for _ in range(3)])
            has_offset = True
        elif word == "CHANNELS":
            _parse_channels(toks, h, joint, line)
        elif word == "JOINT":
            _parse_joint(toks, h, parent=index)
        elif word == "END":
            toks.expect("Site")
            toks.expect("{")
            toks.expect("OFFSET")
            for _ in range(3):
                toks.number("End Site OFFSET")
            toks.expect("}")
            h.end_sites += 1
        elif tok == "}":
            if not has_offset:
                raise toks.fail(f"joint {name!r} has no OFFSET", line)
            return
        else:
            raise toks.fail(f"unexpected {tok!r} in joint {name!r}", line)


def _parse_channels(toks: _Tokens, h: BvhHierarchy, joint: BvhJoint, line: int) -> None:
    count = toks.number("the channel count")
    if count != int(count) or not 0 <= count <= 6:
        raise toks.fail(f"channel count must be 0-6, got {count:g}", line)
    seen: set[str] = set()
    for _ in range(int(count)):
        tok, cline = toks.next("a channel name")
        key = tok.lower()
        if len(key) < 2 or key[0] not in _AXES or key[1:] not in ("position", "rotation"):
            raise toks.fail(
                f"unknown channel {tok!r}; expected [XYZ]position or [XYZ]rotation", cline
            )
        if key in seen:
            raise toks.fail(f"channel {tok!r} listed twice in joint {joint.name!r}", cline)
        seen.add(key)
        joint.channels.append((key[1], _AXES[key[0]], h.num_channels))
        h.num_channels += 1


def parse_motion(lines: list[str], h: BvhHierarchy, source: str) -> tuple[np.ndarray, float]:
    """(frames, channels) values and the frame time, checked against the header and finiteness."""
    i = h.motion_line + 1
    frames_line, frames_tok = _header_value(lines, i, "Frames:", source)
    i, time_tok = _header_value(lines, frames_line, "Frame Time:", source)
    try:
        num_frames = int(frames_tok)
    except ValueError:
        raise ValueError(f"{source}:{frames_line}: bad Frames count {frames_tok!r}") from None
    if num_frames < 1:
        raise ValueError(f"{source}:{frames_line}: Frames must be >= 1, got {num_frames}")
    try:
        frame_time = float(time_tok)
    except ValueError:
        frame_time = float("nan")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"{source}:{i}: Frame Time must be a positive number, got {time_tok!r}")
    numbered = [(n + 1, ln) for n, ln in enumerate(lines[i:], start=i) if ln.strip()]
    data = _numbers(numbered, h.num_channels, source)
    if data.shape[0] != num_frames:
        last = numbered[-1][0] if numbered else i
        raise ValueError(
            f"{source}:{last}: header says Frames: {num_frames} but the file has "
            f"{data.shape[0]} motion lines (truncated file or bad Frames count)"
        )
    return data, frame_time


def _header_value(lines: list[str], i: int, key: str, source: str) -> tuple[int, str]:
    """From 0-based line i, skip blanks; return (1-based line number of `key`, its value)."""
    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines):
        raise ValueError(f"{source}:{len(lines)}: file ends before {key!r} (truncated file?)")
    line = lines[i].strip()
    if not line.lower().startswith(key.lower()):
        raise ValueError(f"{source}:{i + 1}: expected {key!r}, got {line[:40]!r}")
    return i + 1, line[len(key) :].strip()


def _numbers(numbered: list[tuple[int, str]], width: int, source: str) -> np.ndarray:
    """Fast path: one numpy parse. On any failure, locate the first bad line for the message."""
    if not numbered:
        return np.zeros((0, width))
    if width == 0:
        raise ValueError(f"{source}:{numbered[0][0]}: motion data but the skeleton has no channels")
    try:
        data = np.loadtxt([ln for _, ln in numbered], dtype=np.float64, ndmin=2, comments=None)
    except ValueError as exc:
        _diagnose(numbered, width, source)
        raise ValueError(f"{source}: cannot parse the motion data: {exc}") from None
    if data.shape[1] != width:
        _diagnose(numbered, width, source)
        raise ValueError(f"{source}: motion lines have {data.shape[1]} values, expected {width}")
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(
            f"{source}:{numbered[row][0]}: non-finite value {data[row, col]} in channel {col + 1}"
        )
    return data


def _diagnose(numbered: list[tuple[int, str]], width: int, source: str) -> None:
    for line_no, line in numbered:
        values = line.split()
        if len(values) != width:
            raise ValueError(
                f"{source}:{line_no}: motion line has {len(values)} values, expected {width} "
                "(one per channel)"
            )
        for k, tok in enumerate(values):
            try:
                float(tok)
            except ValueError:
                raise ValueError(
                    f"{source}:{line_no}: channel {k + 1} is not a number: {tok!r}"
                ) from None


def local_rotations(joints: list[BvhJoint], data: np.ndarray) -> np.ndarray:
    """(T, J, 3, 3) joint rotations from the channels; one Euler call per distinct axis order."""
    t = data.shape[0]
    local = np.broadcast_to(np.eye(3), (t, len(joints), 3, 3)).copy()
    by_order: dict[str, tuple[list[int], list[list[int]]]] = {}
    for j, joint in enumerate(joints):
        rot_channels = [(axis, col) for kind, axis, col in joint.channels if kind == "r"]
        if rot_channels:
            order = "".join("XYZ"[axis] for axis, _ in rot_channels)
            members, cols = by_order.setdefault(order, ([], []))
            members.append(j)
            cols.append([col for _, col in rot_channels])
    for order, (members, cols) in by_order.items():
        local[:, members] = rot.euler_to_matrix(data[:, np.array(cols)], order)
    return local


def forward_kinematics(joints: list[BvhJoint], data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global positions (T, J, 3) in file units and global rotations (T, J, 3, 3)."""
    t = data.shape[0]
    positions = np.empty((t, len(joints), 3))
    rotations = local_rotations(joints, data)  # made global in place, parents first
    for j, joint in enumerate(joints):
        local_t = np.broadcast_to(joint.offset, (t, 3))
        pos_channels = [(axis, col) for kind, axis, col in joint.channels if kind == "p"]
        if pos_channels:
            local_t = local_t.copy()
            for axis, col in pos_channels:
                local_t[:, axis] = data[:, col]
        p = joint.parent
        if p < 0:
            positions[:, j] = local_t
        else:
            parent_r = rotations[:, p]
            positions[:, j] = positions[:, p] + np.einsum("tij,tj->ti", parent_r, local_t)
            rotations[:, j] = parent_r @ rotations[:, j]
    return positions, rotations


def skeleton_span(positions0: np.ndarray, parents: list[int]) -> float:
    """Longest path between two joints along the bones (file units), from one frame's positions.

    Pose-independent, unlike a bounding box: a human is ~1.5-2.5 of it in metres, ~150-250 in cm.
    A root with a single child is a placement node (e.g. Bandai's `joint_Root` on the floor under
    `Hips`): its link carries the world translation, not a bone, so it is left out.
    """
    placement_root = parents.count(0) == 1
    down = np.zeros(len(parents))  # longest bone path from each joint down into its subtree
    span = 0.0
    for j in range(len(parents) - 1, 0, -1):
        p = parents[j]
        if p == 0 and placement_root:
            continue
        branch = down[j] + float(np.linalg.norm(positions0[j] - positions0[p]))
        span = max(span, down[p] + branch)
        down[p] = max(down[p], branch)
    return span


def guess_units(span: float) -> tuple[str, str]:
    """(unit, reason) from the skeleton span: <= 5 units → m, <= 500 → cm, larger → mm."""
    unit = "m" if span <= 5.0 else "cm" if span <= 500.0 else "mm"
    return unit, f"guessed {unit}: skeleton span {span:.3g} units (<=5 m, <=500 cm, else mm)"


def _fps(frame_time: float) -> float:
    fps = 1.0 / frame_time
    # "0.0333333" means 30 Hz: snap to the integer when within 0.01 %.
    return float(round(fps)) if abs(fps - round(fps)) < 1e-4 * fps else fps


def clip_name(path: Path) -> str:
    name = path.name
    for suffix in (".gz", ".bvh", ".amc", ".npz"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
    return name


def read_bvh(path: str | Path, *, units: str | None = None) -> MocapClip:
    """Read a `.bvh` or `.bvh.gz` file into world-space globals in metres, in the file's axes."""
    path = Path(path)
    if units is not None and units not in LENGTH_UNITS:
        raise ValueError(f"unknown units {units!r}; expected one of {sorted(LENGTH_UNITS)}")
    return bvh_from_text(read_text(path), str(path), units=units, name=clip_name(path))


def bvh_from_text(text: str, source: str, *, units: str | None = None, name: str = "") -> MocapClip:
    """Parse BVH text; `source` names it in error messages and meta["file"]."""
    lines = text.splitlines()
    hierarchy = parse_hierarchy(lines, source)
    data, frame_time = parse_motion(lines, hierarchy, source)
    joints = hierarchy.joints
    parents = [j.parent for j in joints]
    positions, rotations = forward_kinematics(joints, data)
    span = skeleton_span(positions[0], parents)
    if units is None:
        units, reason = guess_units(span)
    else:
        reason = f"given: {units} (skeleton span {span:.3g} units)"
    scale = LENGTH_UNITS[units]
    return MocapClip(
        name=name,
        joint_names=[j.name for j in joints],
        parents=parents,
        offsets=np.stack([j.offset for j in joints]) * scale,
        global_positions=positions * scale,
        global_rotations=rotations,
        fps=_fps(frame_time),
        source_format="bvh",
        units_guess=units,
        meta={
            "file": source,
            "length_scale": repr(scale),
            "units_reason": reason,
            "up_axis": "y",
            "frame_time": repr(frame_time),
            "channels": str(hierarchy.num_channels),
            "end_sites": str(hierarchy.end_sites),
        },
    )
