"""CMU / Acclaim ASF skeleton + AMC motion reader (plain or gzip, CRLF or LF) → `MocapClip`.

Conventions (Acclaim spec, as CMU's own viewer applies them):
- An Euler triple with order "XYZ" (a bone's `axis`, the root `orientation`, the dof values) is
  applied in the listed order about FIXED axes: R = Rz @ Ry @ Rx. (BVH is the opposite, intrinsic.)
- Each bone has a local frame C (its `axis`); its dof values give M; its parent-relative rotation is
  L = C M C⁻¹, and its global rotation G = G_parent L (identity in the rest pose).
- `direction` is in world axes of the rest pose; a bone's end = its start + G · direction · length.

Joints reported: `root` (the root position and rotation), then every bone in hierarchy order. A
bone's joint POSITION is where the bone STARTS (= its parent's end; e.g. `lfemur` = hip,
`ltibia` = knee, `lfoot` = ankle, `lhumerus` = shoulder, `lradius` = elbow, `lwrist` = wrist,
`head` = top of the neck), and its ROTATION is that bone's G (rest-relative, so zero dofs give
identity). Leaf bones' end points (toe tips, finger tips, top of the head) are not reported.

Lengths: ASF `:units length L` means one file unit is 1/L inches, so metres = value x 0.0254 / L
(0.056444 for CMU's 0.45), unless `units=` names the unit. AMC has no frame rate: 120 Hz (CMU)
unless `fps=` says otherwise. CMU data is Y-up right-handed, so no axis change.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model import rotations_np as rot
from model.data.bvh import LENGTH_UNITS, clip_name, read_text
from model.data.mocap import MocapClip

CMU_FPS = 120.0
_ROT_DOFS = ("rx", "ry", "rz")
_ROOT_CHANNELS = ("TX", "TY", "TZ", "RX", "RY", "RZ")


@dataclass
class AsfBone:
    name: str
    direction: np.ndarray  # unit vector, world axes of the rest pose
    length: float  # file units
    axis: np.ndarray  # Euler angles of the bone's local frame, in degrees
    axis_order: str
    dof: list[str]  # subset of rx, ry, rz in AMC value order
    line: int


@dataclass
class AsfSkeleton:
    source: str
    length_unit: float = 1.0
    angle_deg: bool = True
    root_order: list[str] = field(default_factory=lambda: list(_ROOT_CHANNELS))
    root_axis: str = "XYZ"
    root_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    root_orientation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # degrees
    bones: dict[str, AsfBone] = field(default_factory=dict)
    parent_of: dict[str, str] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)  # "root" then bones, parents first

    def parents(self) -> list[int]:
        index = {name: i for i, name in enumerate(self.order)}
        return [-1] + [index[self.parent_of[name]] for name in self.order[1:]]


def fixed_axes_euler(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """Rotations applied in the listed order about fixed axes ("XYZ" → Rz @ Ry @ Rx)."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    return rot.euler_to_matrix(angles[..., ::-1], order[::-1])


def _fail(source: str, line: int, msg: str) -> ValueError:
    return ValueError(f"{source}:{line}: {msg}")


def _floats(source: str, line: int, tokens: list[str], n: int, what: str) -> np.ndarray:
    if len(tokens) < n:
        raise _fail(source, line, f"{what} needs {n} numbers, got {len(tokens)}")
    try:
        values = np.array([float(t) for t in tokens[:n]])
    except ValueError:
        raise _fail(source, line, f"{what}: expected {n} numbers, got {tokens[:n]}") from None
    if not np.isfinite(values).all():
        raise _fail(source, line, f"{what} has non-finite values {tokens[:n]}")
    return values


def parse_asf(text: str, source: str) -> AsfSkeleton:
    skel = AsfSkeleton(source=source)
    section = ""
    bone: dict[str, tuple[int, list[str]]] | None = None
    hierarchy_open = False
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if line.startswith(":"):
            if bone is not None:
                raise _fail(source, n, "bone block not closed with 'end'")
            words = line.split()
            section = words[0][1:].lower()
            continue
        tokens = line.split()
        key = tokens[0].lower()
        if section == "units":
            _units_line(skel, n, key, tokens[1:])
        elif section == "root":
            _root_line(skel, n, key, tokens[1:])
        elif section == "bonedata":
            if key == "begin":
                if bone is not None:
                    raise _fail(source, n, "'begin' before the previous bone's 'end'")
                bone = {"begin": (n, [])}
            elif key == "end":
                if bone is None:
                    raise _fail(source, n, "'end' without 'begin'")
                _add_bone(skel, bone, n)
                bone = None
            elif bone is None:
                raise _fail(source, n, f"{tokens[0]!r} outside a begin/end bone block")
            elif not line.startswith("("):  # '(' lines continue `limits`, ignored
                bone[key] = (n, tokens[1:])
        elif section == "hierarchy":
            if key == "begin":
                hierarchy_open = True
            elif key == "end":
                hierarchy_open = False
            elif not hierarchy_open:
                raise _fail(source, n, f"hierarchy line outside begin/end: {line!r}")
            else:
                _hierarchy_line(skel, n, tokens)
    if bone is not None:
        last = max(line for line, _ in bone.values())
        raise _fail(source, last, "file ends inside a bone block (truncated file?)")
    if hierarchy_open:
        raise _fail(source, len(text.splitlines()), "file ends inside :hierarchy (no 'end')")
    _order_bones(skel)
    return skel


def _units_line(skel: AsfSkeleton, n: int, key: str, args: list[str]) -> None:
    if key == "length":
        value = _floats(skel.source, n, args, 1, "units length")[0]
        if value <= 0:
            raise _fail(skel.source, n, f"units length must be > 0, got {value}")
        skel.length_unit = float(value)
    elif key == "angle":
        unit = args[0].lower() if args else ""
        if unit not in ("deg", "rad"):
            raise _fail(skel.source, n, f"units angle must be deg or rad, got {unit!r}")
        skel.angle_deg = unit == "deg"


def _deg(skel: AsfSkeleton, values: np.ndarray) -> np.ndarray:
    return values if skel.angle_deg else np.rad2deg(values)


def _root_line(skel: AsfSkeleton, n: int, key: str, args: list[str]) -> None:
    if key == "order":
        order = [a.upper() for a in args]
        bad = [a for a in order if a not in _ROOT_CHANNELS]
        if bad or len(set(order)) != len(order):
            raise _fail(skel.source, n, f"root order must use TX TY TZ RX RY RZ once each: {args}")
        skel.root_order = order
    elif key == "axis":
        skel.root_axis = _axis_order(skel.source, n, args[0] if args else "")
    elif key == "position":
        skel.root_position = _floats(skel.source, n, args, 3, "root position")
    elif key == "orientation":
        skel.root_orientation = _deg(skel, _floats(skel.source, n, args, 3, "root orientation"))


def _axis_order(source: str, n: int, order: str) -> str:
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise _fail(source, n, f"axis order must be a permutation of XYZ, got {order!r}")
    return order


def _add_bone(skel: AsfSkeleton, fields: dict[str, tuple[int, list[str]]], end_line: int) -> None:
    src = skel.source
    for key in ("name", "direction", "length", "axis"):
        if key not in fields or not fields[key][1]:
            raise _fail(src, end_line, f"bone block ending here has no {key!r}")
    name_line, name_args = fields["name"]
    name = name_args[0]
    if name in skel.bones or name == "root":
        raise _fail(src, name_line, f"duplicate bone name {name!r}")
    d_line, d_args = fields["direction"]
    direction = _floats(src, d_line, d_args, 3, "direction")
    l_line, l_args = fields["length"]
    length = float(_floats(src, l_line, l_args, 1, "length")[0])
    norm = float(np.linalg.norm(direction))
    if length < 0 or (length > 0 and norm < 1e-9):
        raise _fail(src, d_line, f"bone {name!r} needs a non-zero direction and length >= 0")
    a_line, a_args = fields["axis"]
    axis = _deg(skel, _floats(src, a_line, a_args, 3, "axis"))
    axis_order = _axis_order(src, a_line, a_args[3] if len(a_args) > 3 else "")
    dof_line, dof_args = fields.get("dof", (name_line, []))
    dof = [d.lower() for d in dof_args]
    bad = [d for d in dof if d not in _ROT_DOFS]
    if bad or len(set(dof)) != len(dof):
        raise _fail(src, dof_line, f"unsupported dof {dof_args} (only rx ry rz, once each)")
    skel.bones[name] = AsfBone(
        name, direction / max(norm, 1e-12), length, axis, axis_order, dof, name_line
    )


def _hierarchy_line(skel: AsfSkeleton, n: int, tokens: list[str]) -> None:
    parent, children = tokens[0], tokens[1:]
    for name in [parent, *children]:
        if name != "root" and name not in skel.bones:
            raise _fail(skel.source, n, f"unknown bone {name!r} in the hierarchy")
    for child in children:
        if child == "root" or child in skel.parent_of:
            raise _fail(skel.source, n, f"bone {child!r} is given a second parent")
        skel.parent_of[child] = parent


def _order_bones(skel: AsfSkeleton) -> None:
    children: dict[str, list[str]] = {}
    for child, parent in skel.parent_of.items():
        children.setdefault(parent, []).append(child)
    order, stack = [], ["root"]
    while stack:  # depth-first, parents before children, children in file order
        name = stack.pop()
        order.append(name)
        stack.extend(reversed(children.get(name, [])))
    missing = [b for b in skel.bones.values() if b.name not in order]
    if missing:
        names = [b.name for b in missing]
        raise _fail(
            skel.source, missing[0].line, f"bones not linked to root in :hierarchy: {names}"
        )
    skel.order = order


@dataclass
class AmcMotion:
    root: np.ndarray  # (T, len(root_order)) in root_order
    bones: dict[str, np.ndarray]  # name → (T, len(dof)), degrees


class _FrameTable:
    """AMC values as text, one row per frame and a fixed column slot per bone with dofs."""

    def __init__(self, skel: AsfSkeleton, source: str) -> None:
        self.source = source
        widths = {"root": len(skel.root_order)} | {
            b.name: len(b.dof) for b in skel.bones.values() if b.dof
        }
        self.slots: dict[str, tuple[int, int]] = {}
        self.width = 0
        for name, width in widths.items():
            self.slots[name] = (self.width, width)
            self.width += width
        self.rows: list[list[str]] = []
        self.row_lines: list[list[int]] = []  # line number of each value, for error messages
        self.seen: set[str] = set()
        self.frame_no = self.frame_line = 0

    def start_frame(self, number: int, line: int) -> None:
        self.finish_frame()
        if self.rows and number != self.frame_no + 1:
            raise _fail(self.source, line, f"frame number {number} after {self.frame_no}")
        self.frame_no, self.frame_line, self.seen = number, line, set()
        self.rows.append([""] * self.width)
        self.row_lines.append([line] * self.width)

    def add(self, name: str, values: list[str], line: int) -> None:
        if not self.rows:
            raise _fail(self.source, line, f"{name!r} before the first frame number")
        if name not in self.slots:
            raise _fail(self.source, line, f"unknown bone {name!r} (no bone with dofs in the ASF)")
        if name in self.seen:
            raise _fail(self.source, line, f"bone {name!r} twice in frame {self.frame_no}")
        start, width = self.slots[name]
        if len(values) != width:
            raise _fail(self.source, line, f"{name!r} has {len(values)} values, expected {width}")
        self.rows[-1][start : start + width] = values
        self.row_lines[-1][start : start + width] = [line] * width
        self.seen.add(name)

    def finish_frame(self) -> None:
        if self.rows and len(self.seen) != len(self.slots):
            missing = sorted(set(self.slots) - self.seen)
            raise _fail(
                self.source,
                self.frame_line,
                f"frame {self.frame_no} has no line for bones {missing} (truncated file?)",
            )


def parse_amc(text: str, source: str, skel: AsfSkeleton) -> AmcMotion:
    """Frames of `bone v1 v2 ...` lines; every bone with dofs must appear once per frame."""
    table = _FrameTable(skel, source)
    angle_deg = skel.angle_deg
    last_line = 1
    for n, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        last_line = n
        if tokens[0].startswith(":"):
            angle_deg = {":DEGREES": True, ":RADIANS": False}.get(tokens[0].upper(), angle_deg)
        elif len(tokens) == 1 and tokens[0].isascii() and tokens[0].isdigit():
            table.start_frame(int(tokens[0]), n)
        else:
            table.add(tokens[0], tokens[1:], n)
    if not table.rows:
        raise _fail(source, last_line, "no frames in the AMC file")
    table.finish_frame()
    data = _to_floats(table.rows, table.row_lines, source)
    if not angle_deg:
        for name, (start, width) in table.slots.items():
            cols = [start + k for k in range(width) if _is_angle(skel, name, k)]
            data[:, cols] = np.rad2deg(data[:, cols])
    slots = table.slots
    return AmcMotion(
        root=data[:, : slots["root"][1]],
        bones={name: data[:, s : s + w] for name, (s, w) in slots.items() if name != "root"},
    )


def _is_angle(skel: AsfSkeleton, name: str, k: int) -> bool:
    return name != "root" or skel.root_order[k].startswith("R")


def _to_floats(rows: list[list[str]], row_lines: list[list[int]], source: str) -> np.ndarray:
    try:
        data = np.array(rows, dtype=np.float64)
    except ValueError:
        for values, lines in zip(rows, row_lines, strict=True):
            for v, n in zip(values, lines, strict=True):
                try:
                    float(v)
                except ValueError:
                    raise _fail(source, n, f"not a number: {v!r}") from None
        raise
    bad = np.argwhere(~np.isfinite(data))
    if bad.size:
        r, c = bad[0]
        raise _fail(source, row_lines[r][c], f"non-finite value {rows[r][c]!r}")
    return data


def amc_forward_kinematics(
    skel: AsfSkeleton, motion: AmcMotion
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint (bone start) positions (T, J, 3) and rotations (T, J, 3, 3) in ASF units, and the
    rest offsets (J, 3)."""
    t = motion.root.shape[0]
    j_count = len(skel.order)
    positions = np.empty((t, j_count, 3))
    rotations = np.empty((t, j_count, 3, 3))
    ends = np.empty((t, j_count, 3))
    offsets = np.zeros((j_count, 3))
    rest_bone = {"root": np.zeros(3)} | {
        b.name: b.direction * b.length for b in skel.bones.values()
    }

    order = skel.root_order
    trans = {c: motion.root[:, k] for k, c in enumerate(order) if c.startswith("T")}
    root_pos = np.stack(
        [trans.get(f"T{a}", np.full(t, skel.root_position[i])) for i, a in enumerate("XYZ")], -1
    )
    r_cols = [k for k, c in enumerate(order) if c.startswith("R")]
    c_root = fixed_axes_euler(skel.root_orientation, skel.root_axis)
    m_root = fixed_axes_euler(motion.root[:, r_cols], "".join(order[k][1] for k in r_cols))
    positions[:, 0] = ends[:, 0] = root_pos
    rotations[:, 0] = c_root @ m_root @ c_root.T
    offsets[0] = skel.root_position

    parents = skel.parents()
    for j in range(1, j_count):
        bone = skel.bones[skel.order[j]]
        p = parents[j]
        c = fixed_axes_euler(bone.axis, bone.axis_order)
        if bone.dof:
            m = fixed_axes_euler(motion.bones[bone.name], "".join(d[1].upper() for d in bone.dof))
            rotations[:, j] = rotations[:, p] @ (c @ m @ c.T)
        else:
            rotations[:, j] = rotations[:, p]
        positions[:, j] = ends[:, p]
        ends[:, j] = ends[:, p] + rotations[:, j] @ rest_bone[bone.name]
        offsets[j] = rest_bone[skel.parent_of[bone.name]]
    return positions, rotations, offsets


def find_asf(amc_path: Path) -> Path:
    """The subject's skeleton beside the motion: `02_01.amc.gz` → `02.asf`."""
    subject = re.split(r"[_.]", amc_path.name, maxsplit=1)[0]
    tried = [amc_path.with_name(subject + ext) for ext in (".asf", ".ASF")]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    raise ValueError(
        f"{amc_path}: missing ASF skeleton: looked for {tried[0]}; pass the skeleton with asf="
    )


def read_amc(
    path: str | Path,
    *,
    asf: str | Path | None = None,
    units: str | None = None,
    fps: float | None = None,
) -> MocapClip:
    """Read a `.amc`/`.amc.gz` motion with its ASF skeleton into world-space globals (metres)."""
    path = Path(path)
    asf_path = Path(asf) if asf is not None else find_asf(path)
    if not asf_path.is_file():
        raise ValueError(f"{path}: missing ASF skeleton {asf_path}")
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    skel = parse_asf(read_text(asf_path), str(asf_path))
    motion = parse_amc(read_text(path), str(path), skel)
    positions, rotations, offsets = amc_forward_kinematics(skel, motion)
    if units is None:
        scale = 0.0254 / skel.length_unit
        units_guess = f"asf length {skel.length_unit:g} (1/{skel.length_unit:g} inch per unit)"
    elif units in LENGTH_UNITS:
        scale, units_guess = LENGTH_UNITS[units], f"{units} (given)"
    else:
        raise ValueError(f"unknown units {units!r}; expected one of {sorted(LENGTH_UNITS)}")
    return MocapClip(
        name=clip_name(path),
        joint_names=list(skel.order),
        parents=skel.parents(),
        offsets=offsets * scale,
        global_positions=positions * scale,
        global_rotations=rotations,
        fps=float(fps) if fps is not None else CMU_FPS,
        source_format="asf_amc",
        units_guess=units_guess,
        meta={
            "file": str(path),
            "asf": str(asf_path),
            "length_scale": repr(scale),
            "up_axis": "y",
            "joint_point": "bone start (parent's end); root = root position",
            "fps_source": "given" if fps is not None else "CMU default 120 (AMC has no rate)",
        },
    )
