"""Synthetic BVH files in the conventions users export, written from one known body motion.

A `Convention` is a tool's hierarchy (joint names and parents as that tool writes them), where each
joint sits in one shared T-pose (`POINTS`, body frame: +Y up, facing +Z, +X the subject's left,
metres), the rest frames its file uses (`frames`), its world axes (`up`), unit and Euler order.
`bvh_text` writes a short walk-like clip with bent knees and elbows (so hinge axes are defined);
`body_positions` is the same motion by this module's own forward kinematics: every joint's world
position, +Y up, metres, which is where a reader that converts the file to +Y up must put it.

How a file's rest frames relate to the body: each joint j has a constant rest frame Q_j (body axes
-> file joint axes). The file stores offsets o_j = Q_parent^T b_j (b_j: the T-pose offset in body
axes) and global rotations G_j = M B_j Q_j (B_j: the body's rotation of that joint, M: body axes
-> file world axes), so that the file's own FK puts every joint at M p_j. Frame policies:
`world` (Q = I: a T-pose rest, Mixamo, CMU, Rokoko), `zup` (Q = M^T: the rest pose in Z-up axes,
Blender), `along_x` (each joint's +X along its bone, twisted: LAFAN1's Maya-style joint frames),
`down_y` (each joint's -Y along its bone: SlimeVR writes every offset as (0, -length, 0)).

Scipy does the rotation algebra so that nothing here depends on the code under test.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

FPS = 30.0
FRAMES = 24


def _sided(points: dict[str, tuple[float, float, float]]) -> dict[str, np.ndarray]:
    """Left copies at +X ('_l') and mirrored right copies ('_r') of each named point."""
    out = {}
    for name, (x, y, z) in points.items():
        out[f"{name}_l"] = np.array([x, y, z])
        out[f"{name}_r"] = np.array([-x, y, z])
    return out


# One T-pose for every convention, body frame (metres).
POINTS: dict[str, np.ndarray] = {
    **{k: np.array(v) for k, v in {
        "pelvis": (0.0, 0.95, 0.0), "waist": (0.0, 1.05, -0.01), "belly": (0.0, 1.17, -0.01),
        "chest": (0.0, 1.30, 0.0), "neck_base": (0.0, 1.45, -0.01), "neck_mid": (0.0, 1.51, 0.0),
        "skull": (0.0, 1.57, 0.01), "head": (0.0, 1.62, 0.02), "crown": (0.0, 1.78, 0.02),
        "shoulder_root": (0.0, 1.42, -0.01),  # SlimeVR: below the neck base, on the midline
    }.items()},
    **_sided({
        "clavicle": (0.04, 1.41, 0.03), "breast": (0.10, 1.28, 0.09),
        "shoulder": (0.18, 1.42, -0.01), "upper_arm_mid": (0.31, 1.42, -0.015),
        "elbow": (0.45, 1.42, -0.02), "forearm_mid": (0.57, 1.42, -0.01),
        "wrist": (0.70, 1.42, 0.0), "knuckle": (0.78, 1.42, 0.01), "finger": (0.82, 1.42, 0.01),
        "fingertip": (0.86, 1.42, 0.01), "thumb": (0.74, 1.41, 0.05),
        "hip": (0.09, 0.88, 0.0), "thigh_mid": (0.095, 0.68, 0.005), "knee": (0.10, 0.48, 0.01),
        "shin_mid": (0.10, 0.28, -0.005), "ankle": (0.10, 0.08, -0.02),
        "toe": (0.10, 0.02, 0.12), "toe_tip": (0.10, 0.02, 0.20),
        "pelvis_side": (0.10, 1.0, 0.08),
    }),
}  # fmt: skip


@dataclass(frozen=True)
class Joint:
    """name as the tool writes it; point: where it sits in the T-pose; end: its End Site's point
    (leaves only); loose: the tool writes position channels for it too (Blender's unconnected
    bones)."""

    name: str
    parent: str | None
    point: str
    end: str | None = None
    loose: bool = False


@dataclass(frozen=True)
class Convention:
    name: str
    joints: tuple[Joint, ...]
    expected: dict[str, str]  # SMPL joint -> source joint (or the map's "<...>" description)
    frames: str = "world"  # rest-frame policy, see the module docstring
    up: str = "y"  # the file's up axis
    metres_per_unit: float = 0.01
    order: str = "ZXY"  # Euler order of every joint's rotation channels (intrinsic)
    notes: str = ""
    names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(j.name for j in self.joints))


def sided(rows: list[tuple[str, str | None, str, str | None]], left: str, right: str,
          loose: tuple[str, ...] = ()) -> list[Joint]:  # fmt: skip
    """Joints for both sides: '{s}' in names becomes `left`/`right` ('{c}': 'L'/'R'), in points
    '_l'/'_r'."""
    out = []
    for side, word in (("l", left), ("r", right)):
        for name, parent, point, end in rows:
            n = name.replace("{s}", word).replace("{c}", side.upper())
            out.append(
                Joint(
                    n,
                    parent.replace("{s}", word).replace("{c}", side.upper()) if parent else None,
                    point.replace("{s}", side),
                    end.replace("{s}", side) if end else None,
                    loose=name in loose,
                )
            )
    return out


def _rows(rows: list[tuple[str, str | None, str, str | None]]) -> list[Joint]:
    return [Joint(n, p, pt, e) for n, p, pt, e in rows]


# --- motion ---------------------------------------------------------------------------------


def _rx(a: np.ndarray | float) -> np.ndarray:
    return Rotation.from_rotvec(np.outer(np.atleast_1d(a), [1.0, 0.0, 0.0])).as_matrix()


def _ry(a: np.ndarray | float) -> np.ndarray:
    return Rotation.from_rotvec(np.outer(np.atleast_1d(a), [0.0, 1.0, 0.0])).as_matrix()


def _rz(a: np.ndarray | float) -> np.ndarray:
    return Rotation.from_rotvec(np.outer(np.atleast_1d(a), [0.0, 0.0, 1.0])).as_matrix()


def _about(axis: np.ndarray, a: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.outer(a, axis / np.linalg.norm(axis))).as_matrix()


def local_motion(point: str, bone: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(T, 3, 3) body-frame rotation of a joint relative to its parent, by where it sits: hips
    swing, knees and elbows bend 20-75° as hinges, arms hang and swing, the spine and neck sway,
    twist joints (Rigify's `.001`) roll about their bone; everything else is still."""
    w = 2 * np.pi * t / (FRAMES / FPS)  # one cycle per clip
    base, _, side = point.rpartition("_") if point[-2:] in ("_l", "_r") else (point, "", "")
    sign = 1.0 if side == "l" else -1.0
    phase = 0.0 if side == "l" else np.pi
    if base == "hip":
        return _rx(-0.5 * np.sin(w + phase)) @ _rz(sign * 0.1 * (1 + np.cos(w)))
    if base == "knee":
        return _rx(0.35 + 0.45 * (1 + np.sin(w + phase)))
    if base == "ankle":
        return _rx(0.25 * np.sin(w + phase))
    if base == "shoulder":
        return _rz(-sign * (1.1 + 0.15 * np.sin(w))) @ _ry(0.35 * np.sin(w + phase))
    if base == "elbow":
        return _ry(-sign * (0.45 + 0.4 * (1 + np.cos(w + phase))))
    if base in ("waist", "belly", "chest"):
        return _rx(0.1 * np.sin(w)) @ _rz(0.06 * np.cos(w))
    if base in ("neck_base", "neck_mid", "skull"):
        return _rx(0.12 * np.sin(2 * w)) @ _ry(0.2 * np.cos(w))
    if base in ("upper_arm_mid", "forearm_mid", "thigh_mid", "shin_mid"):
        return _about(bone, 0.3 * np.sin(w))
    return np.broadcast_to(np.eye(3), (len(t), 3, 3)).copy()


def root_motion(point: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The root's body rotation (T, 3, 3) and position (T, 3): walking forward, turning."""
    w = 2 * np.pi * t / (FRAMES / FPS)
    rot = _ry(0.4 * np.sin(w)) @ _rx(0.05 * np.cos(2 * w))
    pos = POINTS[point] + np.stack([0.05 * np.sin(w), 0.02 * np.cos(2 * w), 0.8 * t], -1)
    return rot, pos


# --- the file ---------------------------------------------------------------------------------

BODY_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # +Y up -> +Z up


def _world(c: Convention) -> np.ndarray:
    return BODY_TO_ZUP if c.up == "z" else np.eye(3)


def _end_point(j: Joint) -> np.ndarray:
    """A leaf's End Site: its `end` point, else 5 cm above it."""
    return POINTS[j.end] if j.end else POINTS[j.point] + np.array([0.0, 0.05, 0.0])


def _bone(c: Convention, i: int) -> np.ndarray:
    """Body-frame T-pose direction from joint i to its first child (or its End Site)."""
    j = c.joints[i]
    kids = [k for k in c.joints if k.parent == j.name]
    d = (POINTS[kids[0].point] if kids else _end_point(j)) - POINTS[j.point]
    return d / max(float(np.linalg.norm(d)), 1e-9)


def rest_frames(c: Convention) -> np.ndarray:
    """(J, 3, 3) Q_j for the convention's frame policy (see the module docstring)."""
    out = []
    for i in range(len(c.joints)):
        if c.frames == "world":
            q = np.eye(3)
        elif c.frames == "zup":
            q = _world(c).T
        else:
            along = np.array([1.0, 0.0, 0.0] if c.frames == "along_x" else [0.0, -1.0, 0.0])
            turn, _ = Rotation.align_vectors([_bone(c, i)], [along])
            twist = Rotation.from_rotvec(along * (0.5 if c.frames == "along_x" else 0.0))
            q = (turn * twist).as_matrix()
        out.append(q)
    return np.stack(out)


def body_motion(c: Convention) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame global rotations (T, J, 3, 3) and positions (T, J, 3) of every joint."""
    t = np.arange(FRAMES) / FPS
    index = {n: i for i, n in enumerate(c.names)}
    rots = np.zeros((FRAMES, len(c.joints), 3, 3))
    pos = np.zeros((FRAMES, len(c.joints), 3))
    for i, j in enumerate(c.joints):
        if j.parent is None:
            rots[:, i], pos[:, i] = root_motion(j.point, t)
            continue
        p = index[j.parent]
        rots[:, i] = rots[:, p] @ local_motion(j.point, _bone(c, i), t)
        pos[:, i] = pos[:, p] + rots[:, p] @ (POINTS[j.point] - POINTS[c.joints[p].point])
    return rots, pos


def body_positions(c: Convention) -> dict[str, np.ndarray]:
    """The test's own FK: each joint's world position (T, 3), +Y up, metres."""
    _, pos = body_motion(c)
    return {n: pos[:, i] for i, n in enumerate(c.names)}


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.6f}" for v in values)


def bvh_text(c: Convention) -> str:
    """The convention's BVH file of `body_motion`."""
    rots, pos = body_motion(c)
    q, m, scale = rest_frames(c), _world(c), 1.0 / c.metres_per_unit
    index = {n: i for i, n in enumerate(c.names)}
    glob = np.einsum("ij,tkjl->tkil", m, rots) @ q  # G_j = M B_j Q_j
    axes = " ".join(f"{a}rotation" for a in c.order)
    lines, columns = ["HIERARCHY"], []

    def offset(i: int) -> np.ndarray:
        j = c.joints[i]
        if j.parent is None:
            return np.zeros(3)
        p = index[j.parent]
        return q[p].T @ (POINTS[j.point] - POINTS[c.joints[p].point]) * scale

    def write(i: int, depth: int) -> None:
        j, pad = c.joints[i], "  " * depth
        lines.append(f"{pad}{'ROOT' if j.parent is None else 'JOINT'} {j.name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {_fmt(offset(i))}")
        moving = j.parent is None or j.loose
        pre = "6 Xposition Yposition Zposition " if moving else "3 "
        lines.append(f"{pad}  CHANNELS {pre}{axes}")
        columns.append(i)
        kids = [k for k, other in enumerate(c.joints) if other.parent == j.name]
        for k in kids:
            write(k, depth + 1)
        if not kids:
            end = q[i].T @ (_end_point(j) - POINTS[j.point]) * scale
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {_fmt(end)}",
                          f"{pad}  }}"])  # fmt: skip
        lines.append(f"{pad}}}")

    write(0, 0)
    lines += ["MOTION", f"Frames: {FRAMES}", f"Frame Time: {1.0 / FPS:.7f}"]
    for t in range(FRAMES):
        values = []
        for i in columns:
            j = c.joints[i]
            p = index[j.parent] if j.parent else None
            local = glob[t, i] if p is None else glob[t, p].T @ glob[t, i]
            if j.parent is None:
                values.append(m @ pos[t, i] * scale)
            elif j.loose:
                values.append(offset(i))
            values.append(Rotation.from_matrix(local).as_euler(c.order, degrees=True))
        lines.append(_fmt(np.concatenate(values)))
    return "\n".join(lines) + "\n"


def write_bvh(c: Convention, folder: Path) -> Path:
    path = folder / f"{c.name}.bvh"
    path.write_text(bvh_text(c))
    return path


# --- the conventions --------------------------------------------------------------------------


def _expect(common: dict[str, str], left: dict[str, str], right: dict[str, str]) -> dict[str, str]:
    """SMPL joint -> source: side-less joints, then left_/right_ joints from per-side tables."""
    return {
        **common,
        **{f"left_{k}": v for k, v in left.items()},
        **{f"right_{k}": v for k, v in right.items()},
    }


CMU_BVH = Convention(
    "cmu_bvh",
    (
        *_rows([("Hips", None, "pelvis", None)]),
        *sided([("{c}HipJoint", "Hips", "pelvis", None),
                ("{s}Hip", "{c}HipJoint", "hip_{s}", None),
                ("{s}Knee", "{s}Hip", "knee_{s}", None),
                ("{s}Ankle", "{s}Knee", "ankle_{s}", None),
                ("{s}Toe", "{s}Ankle", "toe_{s}", "toe_tip_{s}")], "Left", "Right"),
        *_rows([("lowerback", "Hips", "pelvis", None), ("Chest", "lowerback", "waist", None),
                ("Chest2", "Chest", "chest", None), ("lowerneck", "Chest2", "neck_base", None),
                ("Neck", "lowerneck", "skull", None), ("Head", "Neck", "head", "crown")]),
        *sided([("{s}Collar", "Chest2", "neck_base", None),
                ("{s}Shoulder", "{s}Collar", "shoulder_{s}", None),
                ("{s}Elbow", "{s}Shoulder", "elbow_{s}", None),
                ("{s}Wrist", "{s}Elbow", "wrist_{s}", "knuckle_{s}")], "Left", "Right"),
    ),
    _expect(
        {"pelvis": "Hips", "spine1": "Chest", "spine2": "<between spine1 and spine3>",
         "spine3": "Chest2", "neck": "lowerneck", "head": "Head"},
        {"hip": "LeftHip", "knee": "LeftKnee", "ankle": "LeftAnkle", "foot": "LeftToe",
         "collar": "LeftCollar", "shoulder": "LeftShoulder", "elbow": "LeftElbow",
         "wrist": "LeftWrist"},
        {"hip": "RightHip", "knee": "RightKnee", "ankle": "RightAnkle", "foot": "RightToe",
         "collar": "RightCollar", "shoulder": "RightShoulder", "elbow": "RightElbow",
         "wrist": "RightWrist"},
    ),
    order="ZYX",
    notes="CMU-derived BVH: zero-length LHipJoint/RHipJoint and lowerback at the root, "
    "clavicles from one point",
)  # fmt: skip

CMU_MOTIONBUILDER = Convention(
    "cmu_motionbuilder",
    (
        *_rows([("Hips", None, "pelvis", None)]),
        *sided([("{c}HipJoint", "Hips", "pelvis", None),
                ("{s}UpLeg", "{c}HipJoint", "hip_{s}", None),
                ("{s}Leg", "{s}UpLeg", "knee_{s}", None),
                ("{s}Foot", "{s}Leg", "ankle_{s}", None),
                ("{s}ToeBase", "{s}Foot", "toe_{s}", "toe_tip_{s}")], "Left", "Right"),
        *_rows([("LowerBack", "Hips", "pelvis", None), ("Spine", "LowerBack", "waist", None),
                ("Spine1", "Spine", "chest", None), ("Neck", "Spine1", "neck_base", None),
                ("Neck1", "Neck", "skull", None), ("Head", "Neck1", "head", "crown")]),
        *sided([("{s}Shoulder", "Spine1", "neck_base", None),
                ("{s}Arm", "{s}Shoulder", "shoulder_{s}", None),
                ("{s}ForeArm", "{s}Arm", "elbow_{s}", None),
                ("{s}Hand", "{s}ForeArm", "wrist_{s}", None),
                ("{s}FingerBase", "{s}Hand", "knuckle_{s}", None),
                ("{s}HandIndex1", "{s}FingerBase", "finger_{s}", "fingertip_{s}")],
               "Left", "Right"),
        *sided([("{c}Thumb", "{s}Hand", "thumb_{s}", None)], "Left", "Right"),
    ),
    _expect(
        {"pelvis": "Hips", "spine1": "Spine", "spine2": "<between spine1 and spine3>",
         "spine3": "Spine1", "neck": "Neck", "head": "Head"},
        {"hip": "LeftUpLeg", "knee": "LeftLeg", "ankle": "LeftFoot", "foot": "LeftToeBase",
         "collar": "LeftShoulder", "shoulder": "LeftArm", "elbow": "LeftForeArm",
         "wrist": "LeftHand"},
        {"hip": "RightUpLeg", "knee": "RightLeg", "ankle": "RightFoot", "foot": "RightToeBase",
         "collar": "RightShoulder", "shoulder": "RightArm", "elbow": "RightForeArm",
         "wrist": "RightHand"},
    ),
    order="ZYX",
    notes="CMU's MotionBuilder-friendly BVH: LHipJoint (zero offset) above LeftUpLeg",
)  # fmt: skip

MIXAMO = Convention(
    "mixamo",
    tuple(
        Joint(f"mixamorig:{j.name}", f"mixamorig:{j.parent}" if j.parent else None, j.point,
              j.end)
        for j in (
            *_rows([("Hips", None, "pelvis", None), ("Spine", "Hips", "waist", None),
                    ("Spine1", "Spine", "belly", None), ("Spine2", "Spine1", "chest", None),
                    ("Neck", "Spine2", "neck_base", None), ("Head", "Neck", "head", None),
                    ("HeadTop_End", "Head", "crown", None)]),
            *sided([("{s}Shoulder", "Spine2", "clavicle_{s}", None),
                    ("{s}Arm", "{s}Shoulder", "shoulder_{s}", None),
                    ("{s}ForeArm", "{s}Arm", "elbow_{s}", None),
                    ("{s}Hand", "{s}ForeArm", "wrist_{s}", None),
                    ("{s}HandIndex1", "{s}Hand", "knuckle_{s}", None),
                    ("{s}HandIndex2", "{s}HandIndex1", "finger_{s}", "fingertip_{s}"),
                    ("{s}UpLeg", "Hips", "hip_{s}", None),
                    ("{s}Leg", "{s}UpLeg", "knee_{s}", None),
                    ("{s}Foot", "{s}Leg", "ankle_{s}", None),
                    ("{s}ToeBase", "{s}Foot", "toe_{s}", None),
                    ("{s}Toe_End", "{s}ToeBase", "toe_tip_{s}", None)], "Left", "Right"),
        )
    ),
    {k: (v if v.startswith("<") else f"mixamorig:{v}") for k, v in _expect(
        {"pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2",
         "neck": "Neck", "head": "Head"},
        {"hip": "LeftUpLeg", "knee": "LeftLeg", "ankle": "LeftFoot", "foot": "LeftToeBase",
         "collar": "LeftShoulder", "shoulder": "LeftArm", "elbow": "LeftForeArm",
         "wrist": "LeftHand"},
        {"hip": "RightUpLeg", "knee": "RightLeg", "ankle": "RightFoot", "foot": "RightToeBase",
         "collar": "RightShoulder", "shoulder": "RightArm", "elbow": "RightForeArm",
         "wrist": "RightHand"},
    ).items()},
    notes="Mixamo rig: mixamorig: namespace, three spine joints, HeadTop_End and Toe_End joints",
)  # fmt: skip

LAFAN1 = Convention(
    "lafan1",
    (
        *_rows([("Hips", None, "pelvis", None)]),
        *sided([("{s}UpLeg", "Hips", "hip_{s}", None), ("{s}Leg", "{s}UpLeg", "knee_{s}", None),
                ("{s}Foot", "{s}Leg", "ankle_{s}", None),
                ("{s}Toe", "{s}Foot", "toe_{s}", "toe_tip_{s}")], "Left", "Right"),
        *_rows([("Spine", "Hips", "waist", None), ("Spine1", "Spine", "belly", None),
                ("Spine2", "Spine1", "chest", None), ("Neck", "Spine2", "neck_base", None),
                ("Head", "Neck", "head", "crown")]),
        *sided([("{s}Shoulder", "Spine2", "clavicle_{s}", None),
                ("{s}Arm", "{s}Shoulder", "shoulder_{s}", None),
                ("{s}ForeArm", "{s}Arm", "elbow_{s}", None),
                ("{s}Hand", "{s}ForeArm", "wrist_{s}", "knuckle_{s}")], "Left", "Right"),
    ),
    _expect(
        {"pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2",
         "neck": "Neck", "head": "Head"},
        {"hip": "LeftUpLeg", "knee": "LeftLeg", "ankle": "LeftFoot", "foot": "LeftToe",
         "collar": "LeftShoulder", "shoulder": "LeftArm", "elbow": "LeftForeArm",
         "wrist": "LeftHand"},
        {"hip": "RightUpLeg", "knee": "RightLeg", "ankle": "RightFoot", "foot": "RightToe",
         "collar": "RightShoulder", "shoulder": "RightArm", "elbow": "RightForeArm",
         "wrist": "RightHand"},
    ),
    frames="along_x",
    order="ZYX",
    notes="LAFAN1: 22 joints, LeftToe, Spine2; bones along each joint's X, so the rest pose "
    "is no T-pose",
)  # fmt: skip

ROKOKO = Convention(
    "rokoko",
    (
        *_rows([("Hips", None, "pelvis", None)]),
        *sided([("{s}Thigh", "Hips", "hip_{s}", None), ("{s}Shin", "{s}Thigh", "knee_{s}", None),
                ("{s}Foot", "{s}Shin", "ankle_{s}", None),
                ("{s}Toe", "{s}Foot", "toe_{s}", "toe_tip_{s}")], "Left", "Right"),
        *_rows([("Spine1", "Hips", "waist", None), ("Spine2", "Spine1", "belly", None),
                ("Spine3", "Spine2", "chest", None), ("Spine4", "Spine3", "neck_base", None),
                ("Neck", "Spine4", "neck_mid", None), ("Head", "Neck", "head", "crown")]),
        *sided([("{s}Shoulder", "Spine4", "clavicle_{s}", None),
                ("{s}Arm", "{s}Shoulder", "shoulder_{s}", None),
                ("{s}ForeArm", "{s}Arm", "elbow_{s}", None),
                ("{s}Hand", "{s}ForeArm", "wrist_{s}", None),
                ("{s}Finger2Metacarpal", "{s}Hand", "knuckle_{s}", None),
                ("{s}Finger2Proximal", "{s}Finger2Metacarpal", "finger_{s}", "fingertip_{s}")],
               "Left", "Right"),
    ),
    _expect(
        {"pelvis": "Hips", "spine1": "Spine1", "spine2": "Spine2", "spine3": "Spine4",
         "neck": "Neck", "head": "Head"},
        {"hip": "LeftThigh", "knee": "LeftShin", "ankle": "LeftFoot", "foot": "LeftToe",
         "collar": "LeftShoulder", "shoulder": "LeftArm", "elbow": "LeftForeArm",
         "wrist": "LeftHand"},
        {"hip": "RightThigh", "knee": "RightShin", "ankle": "RightFoot", "foot": "RightToe",
         "collar": "RightShoulder", "shoulder": "RightArm", "elbow": "RightForeArm",
         "wrist": "RightHand"},
    ),
    order="YXZ",
    notes="Rokoko Studio (Newton): Thigh/Shin, Spine1-Spine4, arms on Spine4",
)  # fmt: skip

RIGIFY = Convention(
    "rigify",
    (
        *_rows([("DEF-spine", None, "pelvis", None), ("DEF-spine.001", "DEF-spine", "waist", None),
                ("DEF-spine.002", "DEF-spine.001", "belly", None),
                ("DEF-spine.003", "DEF-spine.002", "chest", None),
                ("DEF-spine.004", "DEF-spine.003", "neck_base", None),
                ("DEF-spine.005", "DEF-spine.004", "neck_mid", None),
                ("DEF-spine.006", "DEF-spine.005", "head", "crown")]),
        *sided([("DEF-shoulder.{s}", "DEF-spine.003", "clavicle_{s}", None),
                ("DEF-upper_arm.{s}", "DEF-shoulder.{s}", "shoulder_{s}", None),
                ("DEF-upper_arm.{s}.001", "DEF-upper_arm.{s}", "upper_arm_mid_{s}", None),
                ("DEF-forearm.{s}", "DEF-upper_arm.{s}.001", "elbow_{s}", None),
                ("DEF-forearm.{s}.001", "DEF-forearm.{s}", "forearm_mid_{s}", None),
                ("DEF-hand.{s}", "DEF-forearm.{s}.001", "wrist_{s}", "knuckle_{s}"),
                ("DEF-breast.{s}", "DEF-spine.003", "breast_{s}", None),
                ("DEF-pelvis.{s}", "DEF-spine", "pelvis", "pelvis_side_{s}"),
                ("DEF-thigh.{s}", "DEF-spine", "hip_{s}", None),
                ("DEF-thigh.{s}.001", "DEF-thigh.{s}", "thigh_mid_{s}", None),
                ("DEF-shin.{s}", "DEF-thigh.{s}.001", "knee_{s}", None),
                ("DEF-shin.{s}.001", "DEF-shin.{s}", "shin_mid_{s}", None),
                ("DEF-foot.{s}", "DEF-shin.{s}.001", "ankle_{s}", None),
                ("DEF-toe.{s}", "DEF-foot.{s}", "toe_{s}", "toe_tip_{s}")], "L", "R",
               loose=("DEF-shoulder.{s}", "DEF-breast.{s}", "DEF-pelvis.{s}", "DEF-thigh.{s}")),
    ),
    _expect(
        {"pelvis": "DEF-spine", "spine1": "DEF-spine.001", "spine2": "DEF-spine.002",
         "spine3": "DEF-spine.003", "neck": "DEF-spine.004", "head": "DEF-spine.006"},
        {"hip": "DEF-thigh.L", "knee": "DEF-shin.L", "ankle": "DEF-foot.L", "foot": "DEF-toe.L",
         "collar": "DEF-shoulder.L", "shoulder": "DEF-upper_arm.L", "elbow": "DEF-forearm.L",
         "wrist": "DEF-hand.L"},
        {"hip": "DEF-thigh.R", "knee": "DEF-shin.R", "ankle": "DEF-foot.R", "foot": "DEF-toe.R",
         "collar": "DEF-shoulder.R", "shoulder": "DEF-upper_arm.R", "elbow": "DEF-forearm.R",
         "wrist": "DEF-hand.R"},
    ),
    frames="zup",
    up="z",
    metres_per_unit=1.0,
    order="XYZ",
    notes="Blender Rigify deform bones as Blender's BVH exporter writes them: Z-up, metres, "
    "twist bones, no pelvis or head name, position channels on unconnected bones",
)  # fmt: skip

SLIMEVR = Convention(
    "slimevr",
    (
        *_rows([("HEAD", None, "crown", None), ("NECK", "HEAD", "skull", None),
                ("UPPER_CHEST", "NECK", "neck_base", None), ("CHEST", "UPPER_CHEST", "chest", None),
                ("WAIST", "CHEST", "belly", None), ("HIP", "WAIST", "waist", None)]),
        *sided([("{s}_HIP", "HIP", "pelvis", None),
                ("{s}_UPPER_LEG", "{s}_HIP", "hip_{s}", None),
                ("{s}_LOWER_LEG", "{s}_UPPER_LEG", "knee_{s}", None),
                ("{s}_FOOT", "{s}_LOWER_LEG", "ankle_{s}", "toe_{s}"),
                ("{s}_UPPER_SHOULDER", "NECK", "neck_base", None),
                ("{s}_SHOULDER", "{s}_UPPER_SHOULDER", "shoulder_root", None),
                ("{s}_UPPER_ARM", "{s}_SHOULDER", "shoulder_{s}", None),
                ("{s}_LOWER_ARM", "{s}_UPPER_ARM", "elbow_{s}", None),
                ("{s}_HAND", "{s}_LOWER_ARM", "wrist_{s}", None),
                ("{s}_INDEX_PROXIMAL", "{s}_HAND", "knuckle_{s}", None),
                ("{s}_INDEX_INTERMEDIATE", "{s}_INDEX_PROXIMAL", "finger_{s}", None),
                ("{s}_INDEX_DISTAL", "{s}_INDEX_INTERMEDIATE", "fingertip_{s}", None)],
               "LEFT", "RIGHT"),
    ),
    _expect(
        {"pelvis": "HIP", "spine1": "WAIST", "spine2": "CHEST", "spine3": "UPPER_CHEST",
         "neck": "NECK", "head": "HEAD"},
        {"hip": "LEFT_UPPER_LEG", "knee": "LEFT_LOWER_LEG", "ankle": "LEFT_FOOT",
         "foot": "<from left_ankle>", "collar": "LEFT_SHOULDER", "shoulder": "LEFT_UPPER_ARM",
         "elbow": "LEFT_LOWER_ARM", "wrist": "LEFT_HAND"},
        {"hip": "RIGHT_UPPER_LEG", "knee": "RIGHT_LOWER_LEG", "ankle": "RIGHT_FOOT",
         "foot": "<from right_ankle>", "collar": "RIGHT_SHOULDER", "shoulder": "RIGHT_UPPER_ARM",
         "elbow": "RIGHT_LOWER_ARM", "wrist": "RIGHT_HAND"},
    ),
    frames="down_y",
    metres_per_unit=1.0,
    notes="SlimeVR server's BVH: rooted at HEAD, every offset (0, -parent length, 0), bone-type "
    "names, no toe joint",
)  # fmt: skip

ZUP_SMPL = Convention(
    "zup_smpl",
    (
        *_rows([("Pelvis", None, "pelvis", None)]),
        *sided([("{s}_Hip", "Pelvis", "hip_{s}", None), ("{s}_Knee", "{s}_Hip", "knee_{s}", None),
                ("{s}_Ankle", "{s}_Knee", "ankle_{s}", None),
                ("{s}_Foot", "{s}_Ankle", "toe_{s}", "toe_tip_{s}")], "L", "R"),
        *_rows([("Spine1", "Pelvis", "waist", None), ("Spine2", "Spine1", "belly", None),
                ("Spine3", "Spine2", "chest", None), ("Neck", "Spine3", "neck_base", None),
                ("Head", "Neck", "head", "crown")]),
        *sided([("{s}_Collar", "Spine3", "clavicle_{s}", None),
                ("{s}_Shoulder", "{s}_Collar", "shoulder_{s}", None),
                ("{s}_Elbow", "{s}_Shoulder", "elbow_{s}", None),
                ("{s}_Wrist", "{s}_Elbow", "wrist_{s}", None),
                ("{s}_Hand", "{s}_Wrist", "knuckle_{s}", "fingertip_{s}")], "L", "R"),
    ),
    _expect(
        {"pelvis": "Pelvis", "spine1": "Spine1", "spine2": "Spine2", "spine3": "Spine3",
         "neck": "Neck", "head": "Head"},
        {"hip": "L_Hip", "knee": "L_Knee", "ankle": "L_Ankle", "foot": "L_Foot",
         "collar": "L_Collar", "shoulder": "L_Shoulder", "elbow": "L_Elbow", "wrist": "L_Wrist"},
        {"hip": "R_Hip", "knee": "R_Knee", "ankle": "R_Ankle", "foot": "R_Foot",
         "collar": "R_Collar", "shoulder": "R_Shoulder", "elbow": "R_Elbow", "wrist": "R_Wrist"},
    ),
    up="z",
    metres_per_unit=1.0,
    order="XYZ",
    notes="Z-up world under a Y-up T-pose rest (SMPL-named, as AMASS-to-BVH converters write)",
)  # fmt: skip

CONVENTIONS = (CMU_BVH, CMU_MOTIONBUILDER, MIXAMO, LAFAN1, ROKOKO, RIGIFY, SLIMEVR, ZUP_SMPL)

# SMPL bones that follow their source bone exactly (the child joint has one SMPL child or is a
# leaf); checked where both ends have a source joint of their own.
BONES = [(1, 4), (2, 5), (4, 7), (5, 8), (7, 10), (8, 11), (3, 6), (6, 9), (12, 15),
         (13, 16), (14, 17), (16, 18), (17, 19), (18, 20), (19, 21)]  # fmt: skip


TRACKERS = ("head", "left_wrist", "right_wrist")


@dataclass
class Outcome:
    joint_map: dict[str, str]  # SMPL joint -> what the retargeter matched
    up_axis: str  # the reader's meta
    bone_deg: dict[str, np.ndarray]  # "a->b" -> per-frame angle to the source bone
    tracker_spread_deg: float  # largest drift of R_src^T R_smpl from its mean (head, wrists)


def evaluate(c: Convention, folder: Path) -> Outcome:
    """Write the convention's file, read and retarget it the project's way, and measure every
    checked SMPL bone against this module's FK of the source."""
    from model.data.readers import read_mocap
    from model.data.retarget import retarget
    from model.skeleton import JOINT_NAMES

    clip = read_mocap(write_bvh(c, folder))
    out = retarget(clip, target_fps=FPS)
    g, smpl = out.fk()
    src = body_positions(c)
    frames = body_motion(c)[0] @ rest_frames(c)  # the file's joint frames, +Y up
    found = {k[4:]: v for k, v in out.meta.items() if k.startswith("map.")}
    angles = {}
    for a, b in BONES:
        na, nb = c.expected[JOINT_NAMES[a]], c.expected[JOINT_NAMES[b]]
        if na.startswith("<") or nb.startswith("<"):
            continue
        angles[f"{JOINT_NAMES[a]}->{JOINT_NAMES[b]}"] = angle_deg(
            smpl[:, b] - smpl[:, a], src[nb] - src[na]
        )
    spread = 0.0
    for joint in TRACKERS:
        r_src = frames[:, c.names.index(c.expected[joint])]
        offsets = Rotation.from_matrix(np.swapaxes(r_src, -1, -2) @ g[:, JOINT_NAMES.index(joint)])
        drift = (offsets.mean().inv() * offsets).magnitude()
        spread = max(spread, float(np.degrees(drift).max()))
    return Outcome(found, clip.meta.get("up_axis", ""), angles, spread)


def angle_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between directions (atan2: precise near 0)."""
    cross = np.linalg.norm(np.cross(u, v), axis=-1)
    return np.degrees(np.arctan2(cross, (u * v).sum(-1)))
