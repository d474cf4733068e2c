"""Tracker calibration: from a still T-pose/A-pose capture to per-tracker offsets and the floor.

Model (docs/recording.md, "Calibration"). A tracker does not sit on its SMPL joint: the headset
is ~10 cm in front of the head joint (15), a grip is not the wrist (20, 21). For each role we
solve a rigid offset in the tracker's own frame, so that ``joint_rot = tracker_rot · R_off`` and
``joint_pos = tracker_pos + tracker_rot · t_off`` hold for the calibration pose,
and keep holding as the tracker moves.

The expected joint poses come from the SMPL rest skeleton (`model.skeleton`) in the calibration
pose (T-pose = rest; A-pose = arms lowered by `arm_down_deg`), scaled to the user's height and
placed in the scene:
- floor: given, else ``head tracker height − eye_ratio · user height`` (the headset sits at eye
  level, 0.936 of stature), else y = 0 of the tracking space (OpenXR stage space); the user's
  height, if not given, follows from the head height above that floor;
- yaw: the rest skeleton's wrist-to-wrist direction turned onto the right-to-left hand tracker
  direction (arms in the frontal plane; grips mirrored across the body's midplane keep it exact);
- horizontal position: the head joint is `head_forward_m` behind the headset along that forward
  direction (one pose cannot separate the head's lever arm from the body's position, so this one
  part of it is assumed; everything else is measured).
The tracking→scene transform puts the floor at y = 0 (and, with `recenter`, the user at the
origin facing +Z). Mocap-made recordings carry `Calibration.identity()`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from drivers.base import TRACKED_ROLES, Role, TrackerSample
from model import rotations_np as rot
from model.skeleton import HEAD, LEFT_WRIST, NUM_JOINTS, RIGHT_WRIST, forward_kinematics_np
from model.skeleton import load_body as _load_body

EYE_HEIGHT_RATIO = 0.936  # eye height / stature (adult anthropometric mean)
# Approximate geometry of the SMPL mean body around its joints (metres at rest scale).
FOOT_JOINT_ABOVE_FLOOR = 0.055
HEAD_TOP_ABOVE_HEAD_JOINT = 0.15
ROLE_JOINT = {Role.HEAD: HEAD, Role.LEFT_HAND: LEFT_WRIST, Role.RIGHT_HAND: RIGHT_WRIST}
MAX_CAPTURE_MOTION_M = 0.05
PoseName = Literal["tpose", "apose"]


# --- the calibration ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackerOffset:
    """Tracker → joint: rotation (4,) xyzw applied on the right, lever arm (3,) in tracker frame."""

    rotation: np.ndarray
    translation: np.ndarray


@dataclass(frozen=True)
class Calibration:
    user_height_m: float
    floor_y: float  # the floor's height in the tracking space
    scene_rotation: np.ndarray  # tracking → scene, quaternion (4,)
    scene_translation: np.ndarray  # tracking → scene, metres (3,)
    offsets: Mapping[Role, TrackerOffset]
    pose: str = "identity"

    @classmethod
    def identity(cls, user_height_m: float = 1.7) -> Calibration:
        return cls(user_height_m, 0.0, np.array([0.0, 0, 0, 1]), np.zeros(3), {}, "identity")

    def apply(self, s: TrackerSample) -> TrackerSample:
        """The sample as the pose of its SMPL joint, in the scene frame."""
        q = rot.quat_mul(self.scene_rotation, np.asarray(s.orientation, dtype=np.float64))
        p = rot.quat_rotate(self.scene_rotation, np.asarray(s.position, dtype=np.float64))
        p = p + self.scene_translation
        off = self.offsets.get(s.role)
        if off is not None:
            p = p + rot.quat_rotate(q, off.translation)
            q = rot.quat_mul(q, off.rotation)
        return replace(s, position=p, orientation=q)

    def to_json(self) -> dict[str, Any]:
        return {
            "pose": self.pose,
            "user_height_m": self.user_height_m,
            "floor_y": self.floor_y,
            "scene_rotation": self.scene_rotation.tolist(),
            "scene_translation": self.scene_translation.tolist(),
            "offsets": {
                r.wire_name: {
                    "rotation": o.rotation.tolist(),
                    "translation": o.translation.tolist(),
                }
                for r, o in self.offsets.items()
            },
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any], where: str = "calibration") -> Calibration:
        try:
            offsets = {
                Role.from_name(name): TrackerOffset(
                    _vec(o["rotation"], 4, f"{where}.offsets.{name}.rotation"),
                    _vec(o["translation"], 3, f"{where}.offsets.{name}.translation"),
                )
                for name, o in d.get("offsets", {}).items()
            }
            return cls(
                user_height_m=float(d["user_height_m"]),
                floor_y=float(d["floor_y"]),
                scene_rotation=_vec(d["scene_rotation"], 4, f"{where}.scene_rotation"),
                scene_translation=_vec(d["scene_translation"], 3, f"{where}.scene_translation"),
                offsets=offsets,
                pose=str(d.get("pose", "identity")),
            )
        except KeyError as exc:
            raise ValueError(f"{where}: missing key {exc}") from None
        except (TypeError, AttributeError) as exc:
            raise ValueError(f"{where}: malformed ({exc})") from None

    def dumps(self) -> str:
        return json.dumps(self.to_json(), sort_keys=True)


def _vec(v: Any, n: int, where: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected {n} numbers, got {v!r}") from None
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ValueError(f"{where}: expected {n} finite numbers, got {v!r}")
    return a


def calibration_pose(pose: PoseName, arm_down_deg: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations (22, 3, 3) and joint positions (22, 3) of the rest body in `pose`,
    pelvis at the rest position."""
    body = _load_body("neutral")
    local = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
    if pose == "apose":
        a = math.radians(arm_down_deg)
        local[16] = rot.axis_angle_to_matrix(np.array([0.0, 0.0, -a]))  # left arm (+X) down
        local[17] = rot.axis_angle_to_matrix(np.array([0.0, 0.0, a]))  # right arm (−X) down
    elif pose != "tpose":
        raise ValueError(f"unknown calibration pose {pose!r}; expected 'tpose' or 'apose'")
    return forward_kinematics_np(local, body.rest_joints[0].copy(), body.offsets)


def rest_stature() -> float:
    j = _load_body("neutral").rest_joints
    return float(
        j[HEAD, 1] - min(j[10, 1], j[11, 1]) + FOOT_JOINT_ABOVE_FLOOR + HEAD_TOP_ABOVE_HEAD_JOINT
    )


def _heading(v: np.ndarray) -> float:
    """Angle about +Y that turns +X onto v's horizontal direction."""
    return math.atan2(-float(v[2]), float(v[0]))


def _mean_pose(samples: list[TrackerSample], role: Role) -> tuple[np.ndarray, np.ndarray]:
    if len(samples) < 3:
        raise ValueError(f"calibration needs ≥ 3 samples of {role.wire_name}, got {len(samples)}")
    pos = np.array([s.position for s in samples], dtype=np.float64)
    motion = float(np.linalg.norm(pos - pos.mean(axis=0), axis=1).max())
    if motion > MAX_CAPTURE_MOTION_M:
        raise ValueError(
            f"{role.wire_name} moved {motion * 100:.0f} cm during calibration; hold the pose still"
        )
    quats = np.array([s.orientation for s in samples], dtype=np.float64)
    quats *= np.where(quats @ quats[0] < 0, -1.0, 1.0)[:, None]  # one hemisphere before averaging
    q = quats.mean(axis=0)
    return pos.mean(axis=0), q / np.linalg.norm(q)


def calibrate(
    capture: Iterable[TrackerSample],
    *,
    pose: PoseName = "tpose",
    height_m: float | None = None,
    floor_y: float | None = None,
    head_forward_m: float = 0.10,
    arm_down_deg: float = 45.0,
    recenter: bool = False,
) -> Calibration:
    by_role: dict[Role, list[TrackerSample]] = {r: [] for r in TRACKED_ROLES}
    for s in capture:
        if s.role in by_role:
            by_role[s.role].append(s)
    means = {r: _mean_pose(v, r) for r, v in by_role.items()}
    head_y = float(means[Role.HEAD][0][1])
    if floor_y is None:
        floor_y = head_y - EYE_HEIGHT_RATIO * height_m if height_m is not None else 0.0
    if height_m is None:
        height_m = (head_y - floor_y) / EYE_HEIGHT_RATIO
    if not 0.5 < height_m < 2.8:
        raise ValueError(f"user height {height_m:.2f} m is implausible; check the floor/height")

    # Body yaw: turn the rest skeleton's wrist-to-wrist direction onto the hand trackers'.
    g_rot, g_pos = calibration_pose(pose, arm_down_deg)
    measured = means[Role.LEFT_HAND][0] - means[Role.RIGHT_HAND][0]
    if math.hypot(measured[0], measured[2]) < 0.2:
        raise ValueError("hands are too close together for a T-pose/A-pose calibration")
    rest_lat = g_pos[LEFT_WRIST] - g_pos[RIGHT_WRIST]
    theta = _heading(measured) - _heading(rest_lat)
    body_rot = rot.yaw_matrix(theta)

    scale = height_m / rest_stature()
    rest = _load_body("neutral").rest_joints
    floor_rest = min(rest[10, 1], rest[11, 1]) - FOOT_JOINT_ABOVE_FLOOR
    local = (g_pos - np.array([0.0, floor_rest, 0.0])) * scale  # feet on y = 0, pelvis above
    local = local @ body_rot.T  # rotate into the tracking space
    head_goal = means[Role.HEAD][0] - head_forward_m * body_rot[:, 2]
    origin = np.array([head_goal[0] - local[HEAD, 0], floor_y, head_goal[2] - local[HEAD, 2]])

    scene_rot = rot.matrix_to_quat(body_rot.T) if recenter else np.array([0.0, 0, 0, 1])
    scene_t = -rot.quat_rotate(scene_rot, origin) if recenter else np.array([0.0, -floor_y, 0.0])
    offsets = {}
    for role, (p_t, q_t) in means.items():
        j = ROLE_JOINT[role]
        joint_pos = origin + local[j]
        joint_quat = rot.matrix_to_quat(body_rot @ g_rot[j])
        q_inv = rot.quat_conj(q_t)
        offsets[role] = TrackerOffset(
            rot.quat_mul(q_inv, joint_quat), rot.quat_rotate(q_inv, joint_pos - p_t)
        )
    return Calibration(height_m, floor_y, scene_rot, scene_t, offsets, pose)
