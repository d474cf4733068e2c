"""Foot alignment: no leg joint published under the ground, and a planted foot held still.

The body hangs from the tracked head and nothing in the model's output knows where the floor is,
so a published foot can sink into it or slide while it should stand. Per published frame, on the
world-frame pose:

1. Ground: the floor height, raised where the scene has a surface under the joint: the highest
   support point within SUPPORT_RADIUS horizontally and at most SUPPORT_DEPTH above the joint
   (or above the floor, for a joint under it; higher ones are overhead: a table top over a foot,
   or a surface the joint sank deeper into than that). Support points are the scene's points
   above its floor (`Support`, once per scene), only those of horizontal surfaces when the scene
   has normals (a wall beside a foot is no ground; without normals every point counts), and of
   them those within SUPPORT_REACH of the window's heads (`Support.near`).
2. Contact hold (`hold`): a foot is planted when its ankle or toe is near the ground and its
   ankle moves slowly; while planted its ankle's horizontal position stays where the contact
   began, and after it lifts the hold fades out over RELEASE_FRAMES (no jump). The state crosses
   windows in a `FootContact`, which the caller keeps (stateless per call).
3. Legs (`method="legs"`): two-bone IK puts each ankle on its target (held x, z; height raised
   to the ground): the knee bends in the leg's own plane (its pole kept as predicted, or the
   knee's hinge axis when the leg is straight or bent backwards) and the hip swings the leg by
   the smallest rotation; the foot keeps its world orientation. A toe still under the ground
   turns up about the ankle to rest on it.
4. Whatever the legs cannot reach lifts the whole body: the root rises by the largest remaining
   depth of knees, ankles and toes (and before the IK, by the depth of a hip under the ground,
   so that no leg folds up over it). `method="root"` does only this lift.

Only the legs' rotations and the root change; the caller aligns the hands afterwards (a lifted
root moves the shoulders). Numpy, like `model.arm_ik`: a frame's few 3-vectors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from model import rotations_np as rnp
from model.scene import Scene
from model.skeleton import NUM_JOINTS

Method = Literal["legs", "root"]
METHODS: tuple[Method, ...] = ("legs", "root")
HIPS, KNEES, ANKLES, TOES = [1, 2], [4, 5], [7, 8], [10, 11]  # left, right
_LEG_JOINTS, _LEG_PARENTS = HIPS + KNEES + ANKLES, [0, 0, *HIPS, *KNEES]
CHECKED_JOINTS = (4, 5, 7, 8, 10, 11)  # kept above the ground: knees, ankles, toes

# Ground lookup (metres).
SUPPORT_RADIUS = 0.05  # scene points this close horizontally lie under the joint
SUPPORT_DEPTH = 0.15  # surfaces at most this far above a joint are ones it sank into
SUPPORT_REACH = 1.2  # feet are looked up this far around the head (and not above it by more)
SUPPORT_MARGIN = 0.5  # a look-up of the support near the heads covers this much more
ON_FLOOR = 1e-3  # scene points this close above the floor are on it (float32 rounding)
HORIZONTAL_NORMAL = 0.5  # |n_y| from which a scene point's surface carries a foot
# Contact (metres above the ground, m/s): planted below the first pair and slower than
# CONTACT_SPEED; lifted above the second pair, faster than RELEASE_SPEED, or MAX_HOLD away.
CONTACT_ANKLE, CONTACT_TOE = 0.12, 0.05
RELEASE_ANKLE, RELEASE_TOE = 0.14, 0.07
CONTACT_SPEED, RELEASE_SPEED = 0.2, 0.5
MAX_HOLD = 0.10
RELEASE_FRAMES = 6  # the hold fades out over this many frames (0.2 s at 30 Hz)
# IK: below this sine of the knee angle the leg's plane is undefined (use the hinge axis).
_STRAIGHT = math.sin(math.radians(3.0))
_REACH_MARGIN = 1e-4  # metres kept off full extension
_MOVED = 1e-7  # metres: an ankle target closer than this is where the ankle is (no IK)
_ROUNDING = 1e-9  # metres under the ground that are the IK's rounding, not a lift's cause
_EPS = 1e-12
_QUERY_CHUNK = 32  # ground queries looked up together (bounds the distance table's size)
# axis @ _SKEW is the cross-product matrix [a]x, flattened row-major.
_SKEW = np.array(
    [[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0], [0, -1, 0, 1, 0, 0, 0, 0, 0]],
    dtype=np.float64,
)


@dataclass(frozen=True, eq=False)  # identity: it holds arrays
class Ground:
    """The ground under a window's feet: `floor` (world y) and the support points (P, 3) above
    it near the body (None: the floor alone), kept sorted by x (for the look-up)."""

    floor: float
    points: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.floor):
            raise ValueError(f"ground floor must be finite, got {self.floor}")
        pts = self.points
        if pts is None:
            return
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"ground points must be (P, 3), got {pts.shape}")
        if len(pts) > 1 and (np.diff(pts[:, 0]) < 0).any():
            object.__setattr__(self, "points", pts[np.argsort(pts[:, 0], kind="stable")])


class Support:
    """A scene's surfaces that can carry a foot above its floor, once per scene (one sampler's:
    it remembers its last look-up): the points higher than the floor (with normals: of
    horizontal surfaces only), sorted by x."""

    def __init__(self, floor: float, points: np.ndarray) -> None:
        self.floor = float(floor)
        self.points = points
        self._box: tuple[np.ndarray, np.ndarray] | None = None  # what `_near` holds
        self._near = Ground(self.floor)

    @classmethod
    def of(cls, scene: Scene | None) -> Support:
        """The scene's support (the floor y = 0 alone without a scene)."""
        if scene is None:
            return cls(0.0, np.zeros((0, 3), np.float32))
        floor = float(scene.floor_height)
        keep = scene.points[:, 1] > floor + ON_FLOOR  # points on the floor add nothing to it
        if scene.normals is not None:
            keep &= np.abs(scene.normals[:, 1]) >= HORIZONTAL_NORMAL
        pts = scene.points[keep]
        return cls(floor, pts[np.argsort(pts[:, 0], kind="stable")].astype(np.float32))

    def near(self, heads: np.ndarray) -> Ground:
        """The ground for frames whose tracked heads are (n, 3): the support within reach.
        A look-up covers SUPPORT_MARGIN more, so the next windows' usually reuse it."""
        heads = np.asarray(heads, dtype=np.float64).reshape(-1, 3)
        if len(self.points) == 0 or len(heads) == 0:
            return Ground(self.floor)
        lo = heads.min(axis=0) - SUPPORT_REACH
        hi = heads.max(axis=0) + SUPPORT_REACH
        box = self._box
        if box is None or (lo < box[0]).any() or (hi > box[1]).any():
            lo, hi = lo - SUPPORT_MARGIN, hi + SUPPORT_MARGIN
            a, b = np.searchsorted(self.points[:, 0], [lo[0], hi[0]])
            part = self.points[a:b]
            keep = (part[:, 2] >= lo[2]) & (part[:, 2] <= hi[2]) & (part[:, 1] <= hi[1])
            self._box, self._near = (lo, hi), Ground(self.floor, part[keep])
        return self._near


def ground_heights(ground: Ground, query: np.ndarray) -> np.ndarray:
    """The ground's height (...) under points `query` (..., 3) (step 1 of the module doc)."""
    q = np.asarray(query, dtype=np.float64)
    flat = q.reshape(-1, 3).copy()
    flat[:, 1] = np.maximum(flat[:, 1], ground.floor)  # a joint under the floor: depth from it
    out = np.full(len(flat), ground.floor)
    pts = ground.points
    if pts is None or len(pts) == 0:
        return out.reshape(q.shape[:-1])
    xs = pts[:, 0]
    for s in range(0, len(flat), _QUERY_CHUNK):  # each chunk against the points near it only
        part = flat[s : s + _QUERY_CHUNK]
        lo = part.min(axis=0) - SUPPORT_RADIUS
        hi = part.max(axis=0) + SUPPORT_RADIUS
        a, b = np.searchsorted(xs, [lo[0], hi[0]])  # the strip of x first: points are sorted
        strip = pts[a:b]
        near = strip[
            (strip[:, 2] >= lo[2]) & (strip[:, 2] <= hi[2]) & (strip[:, 1] <= hi[1] + SUPPORT_DEPTH)
        ]
        if len(near) == 0:
            continue
        dx = part[:, None, 0] - near[None, :, 0]
        dz = part[:, None, 2] - near[None, :, 2]
        under = (dx * dx + dz * dz <= SUPPORT_RADIUS**2) & (
            near[None, :, 1] <= part[:, None, 1] + SUPPORT_DEPTH
        )
        top = np.where(under, near[None, :, 1], -np.inf).max(axis=1)
        out[s : s + _QUERY_CHUNK] = np.maximum(out[s : s + _QUERY_CHUNK], top)
    return out.reshape(q.shape[:-1])


@dataclass(frozen=True, eq=False)
class FootContact:
    """Each foot's contact (left, right), carried from one window to the next: held (2,) bool,
    anchor (2, 2) the x, z it is held at, weight (2,) of the hold (1 held, fading to 0 once
    lifted), last (2, 3) the previous frame's ankle as predicted (NaN before the first frame)."""

    held: np.ndarray
    anchor: np.ndarray
    weight: np.ndarray
    last: np.ndarray

    @classmethod
    def start(cls) -> FootContact:
        return cls(np.zeros(2, bool), np.zeros((2, 2)), np.zeros(2), np.full((2, 3), np.nan))

    def __post_init__(self) -> None:
        shapes = {"held": (2,), "anchor": (2, 2), "weight": (2,), "last": (2, 3)}
        for name, shape in shapes.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"FootContact.{name} must be {shape}, got {got}")


@dataclass(frozen=True)
class AlignedFeet:
    """The pose with its feet aligned: local (n, 22, 3, 3), global_rot (n, 22, 3, 3), joints
    (n, 22, 3), root (n, 3), and the contact state after its last frame."""

    local: np.ndarray
    global_rot: np.ndarray
    joints: np.ndarray
    root: np.ndarray
    contact: FootContact


def align_feet(
    local: np.ndarray,
    global_rot: np.ndarray,
    joints: np.ndarray,
    root: np.ndarray,
    ground: Ground,
    contact: FootContact | None = None,
    *,
    fps: float = 30.0,
    method: Method = "legs",
    hold: bool = True,
) -> AlignedFeet:
    """Consecutive frames' pose (local rotations joint 0 global, their world FK, root) with the
    feet on the ground; `contact`: the state after the frame before them (None: a new stream).
    Returns arrays of the input's dtype; the inputs are not modified."""
    n = _check(local, global_rot, joints, root)
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if method not in METHODS:
        raise ValueError(f"unknown foot alignment method {method!r}; expected one of {METHODS}")
    state = FootContact.start() if contact is None else contact
    dtype = np.asarray(joints).dtype
    loc = np.array(local, dtype=np.float64)
    glob = np.array(global_rot, dtype=np.float64)
    pos = np.array(joints, dtype=np.float64)
    rt = np.array(root, dtype=np.float64)
    if n == 0:
        return AlignedFeet(loc, glob, pos, rt, state)
    if method == "legs":
        under = ground_heights(ground, pos[:, ANKLES + TOES + HIPS])
        g_ankle, g_toe = under[:, :2], under[:, 2:4]
        # Hips under the ground: the body first rises until they are on it (legs folded up
        # over a sunken hip would be no pose).
        _raise(pos, rt, (under[:, 4:] - pos[:, HIPS, 1]).max(axis=1))
        ankles = pos[:, ANKLES]
        target = ankles.copy()
        if hold:
            height_a, height_t = ankles[..., 1] - g_ankle, pos[:, TOES, 1] - g_toe
            near = (height_a < CONTACT_ANKLE) | (height_t < CONTACT_TOE)
            stays = (height_a < RELEASE_ANKLE) | (height_t < RELEASE_TOE)
            target[..., [0, 2]], state = _hold(ankles, near, stays, state, fps)
        else:
            state = _released(state, ankles[-1])
        target[..., 1] = np.maximum(ankles[..., 1], g_ankle)
        _legs_ik(loc, glob, pos, target)
        _toes_up(loc, glob, pos, g_toe)
    else:
        state = _released(state, pos[-1, ANKLES])
    _lift(pos, rt, ground)
    cast = [a.astype(dtype, copy=False) for a in (loc, glob, pos, rt)]
    return AlignedFeet(cast[0], cast[1], cast[2], cast[3], state)


def _check(local: np.ndarray, global_rot: np.ndarray, joints: np.ndarray, root: np.ndarray) -> int:
    n = len(np.asarray(joints))
    want = {
        "local": (np.shape(local), (n, NUM_JOINTS, 3, 3)),
        "global_rot": (np.shape(global_rot), (n, NUM_JOINTS, 3, 3)),
        "joints": (np.shape(joints), (n, NUM_JOINTS, 3)),
        "root": (np.shape(root), (n, 3)),
    }
    for name, (got, shape) in want.items():
        if got != shape:
            raise ValueError(f"align_feet: {name} must be {shape}, got {got}")
    return n


def _released(state: FootContact, last_ankles: np.ndarray) -> FootContact:
    """Nothing held (no hold ran), the last predicted ankles remembered."""
    return FootContact(np.zeros(2, bool), state.anchor.copy(), np.zeros(2), last_ankles.copy())


def _hold(
    ankles: np.ndarray, near: np.ndarray, stays: np.ndarray, state: FootContact, fps: float
) -> tuple[np.ndarray, FootContact]:
    """Held ankle x, z (n, 2, 2) for predicted ankles (n, 2, 3): step 2 of the module doc.
    Sequential over frames (each frame's hold depends on the one before): plain floats."""
    held = [bool(h) for h in state.held]
    anchor = [[float(v) for v in a] for a in state.anchor]
    weight = [float(w) for w in state.weight]
    last = [[float(v) for v in a] for a in state.last]
    free_all, near_l, stays_l = ankles[..., [0, 2]].tolist(), near.tolist(), stays.tolist()
    out = np.empty((len(ankles), 2, 2))
    fade = 1.0 / RELEASE_FRAMES
    for t, frame in enumerate(free_all):
        for k, (x, z) in enumerate(frame):
            px, pz = last[k][0], last[k][2]
            speed = math.hypot(x - px, z - pz) * fps if math.isfinite(px + pz) else 0.0
            ax, az = anchor[k]
            if held[k]:
                drift = math.hypot(x - ax, z - az)
                if not stays_l[t][k] or speed > RELEASE_SPEED or drift > MAX_HOLD:
                    held[k] = False
            elif near_l[t][k] and speed < CONTACT_SPEED:
                # Planted where the foot is shown now (mid-fade: not where it is predicted).
                w = weight[k]
                anchor[k] = [x + w * (ax - x), z + w * (az - z)]
                held[k], weight[k] = True, 1.0
            if not held[k]:
                weight[k] = max(0.0, weight[k] - fade)
            w, (ax, az) = weight[k], anchor[k]
            out[t, k] = (x + w * (ax - x), z + w * (az - z))
            last[k] = [x, float(ankles[t, k, 1]), z]
    new = FootContact(np.array(held), np.array(anchor), np.array(weight), np.array(last))
    return out, new


# Few rows of 3-vectors: numpy's per-call cost dominates, so each helper is one or two calls
# (a batched matmul for a dot product, a skew matrix for a cross product).
def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (u[..., None, :] @ v[..., :, None])[..., 0, 0]


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(_dot(v, v))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(_norm(v), _EPS)[..., None]


def _skew(u: np.ndarray) -> np.ndarray:
    """Cross-product matrices [u]x (..., 3, 3): [u]x v = u × v."""
    return (u @ _SKEW).reshape(*u.shape[:-1], 3, 3)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _apply(_skew(u), v)


def _apply(rot: np.ndarray, v: np.ndarray) -> np.ndarray:
    return (rot @ v[..., None])[..., 0]


def _where(mask: np.ndarray, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """`new` where `mask` (broadcast over trailing axes), else `old` (exactly)."""
    if mask.all():
        return new
    return np.where(mask.reshape(mask.shape + (1,) * (new.ndim - mask.ndim)), new, old)


def _legs_ik(loc: np.ndarray, glob: np.ndarray, pos: np.ndarray, target: np.ndarray) -> None:
    """Put each ankle on its `target` (n, 2, 3) where the leg reaches (in place; step 3)."""
    h, k, a, f = pos[:, HIPS], pos[:, KNEES], pos[:, ANKLES], pos[:, TOES]
    move = _norm(target - a) > _MOVED  # (n, 2); the other legs stay exactly as they are
    if not move.any():
        return
    upper, lower = h - k, a - k
    la, lb = _norm(upper), _norm(lower)
    reach = np.clip(_norm(target - h), np.abs(la - lb) + _REACH_MARGIN, la + lb - _REACH_MARGIN)
    cross = _cross(upper, lower)
    axis = _flexion_axis(upper, cross, la, lb, glob[:, KNEES])
    bend = rnp.rodrigues(axis, _bend_angle(upper, lower, cross, axis, la, lb, reach))
    bent = k + _apply(bend, lower)
    swing = rnp.swing(bent - h, target - h)
    turn = np.concatenate([swing, swing @ bend], axis=1)  # (n, 4): hips then knees
    glob[:, HIPS + KNEES] = _where(
        np.tile(move, 2), turn @ glob[:, HIPS + KNEES], glob[:, HIPS + KNEES]
    )
    rel = np.stack([k - h, bent - h], axis=2)  # (n, 2, 2, 3): knee, ankle from the hip
    moved = h[:, :, None] + (swing[:, :, None] @ rel[..., None])[..., 0]
    new_ankle = _where(move, moved[:, :, 1], a)
    pos[:, KNEES] = _where(move, moved[:, :, 0], k)
    pos[:, TOES] = _where(move, new_ankle + (f - a), f)  # the foot keeps its world orientation
    pos[:, ANKLES] = new_ankle
    _relocal(loc, glob, np.tile(move, 3), _LEG_JOINTS, _LEG_PARENTS)


def _relocal(
    loc: np.ndarray, glob: np.ndarray, move: np.ndarray, joints: list[int], parents: list[int]
) -> None:
    """Local rotations of the moved `joints` from their new global ones (parents' unchanged or
    new)."""
    new = np.swapaxes(glob[:, parents], -1, -2) @ glob[:, joints]
    loc[:, joints] = _where(move, new, loc[:, joints])


def _flexion_axis(
    upper: np.ndarray, cross: np.ndarray, la: np.ndarray, lb: np.ndarray, knee_rot: np.ndarray
) -> np.ndarray:
    """Unit axes, all perpendicular to the thigh, about which turning the shin by +θ bends the
    knee further: the leg's own plane (cross = upper × lower) where it is bent forwards, else
    the knee's hinge (its x axis: heel backwards)."""
    size = _norm(cross)
    plane = -cross / np.maximum(size, _EPS)[..., None]
    up = upper / np.maximum(la, _EPS)[..., None]
    hinge = knee_rot[..., :, 0]
    hinge = _unit(hinge - _dot(hinge, up)[..., None] * up)
    natural = (size > _STRAIGHT * la * lb) & (_dot(plane, hinge) > 0.0)
    return np.where(natural[..., None], plane, hinge)


def _bend_angle(
    upper: np.ndarray,
    lower: np.ndarray,
    cross: np.ndarray,
    axis: np.ndarray,
    la: np.ndarray,
    lb: np.ndarray,
    reach: np.ndarray,
) -> np.ndarray:
    """The smallest turn θ of the shin about `axis` (perpendicular to upper) giving
    |hip − ankle| = reach, the nearest reachable distance where no turn gives it:
    upper · R(θ) lower = B cos θ + C sin θ must equal (|upper|² + |lower|² − reach²) / 2."""
    b = _dot(upper, lower)
    c = -_dot(axis, cross)  # upper · (axis × lower) = axis · (lower × upper)
    goal = (la * la + lb * lb - reach * reach) / 2.0
    phase = np.arctan2(c, b)
    spread = np.arccos(np.clip(goal / np.maximum(np.hypot(b, c), _EPS), -1.0, 1.0))
    first, second = _wrap(phase + spread), _wrap(phase - spread)
    # The smaller turn; on a tie (a straight leg) bend forwards (+θ).
    gap = np.abs(first) - np.abs(second)
    pick_first = (gap < -1e-12) | ((np.abs(gap) <= 1e-12) & (first >= second))
    return np.where(pick_first, first, second)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _toes_up(loc: np.ndarray, glob: np.ndarray, pos: np.ndarray, under: np.ndarray) -> None:
    """Turn each foot up about its ankle until its toe is on the ground `under` (n, 2) (in
    place): the toe keeps its heading, at most level with the ankle (the lift does the rest)."""
    low = pos[:, TOES, 1] < under
    if not low.any():
        return
    foot = pos[:, TOES] - pos[:, ANKLES]
    length = _norm(foot)
    flat = np.hypot(foot[..., 0], foot[..., 2])
    turn_ok = low & (flat > 1e-6 * length)  # a foot pointing straight down: the lift
    if not turn_ok.any():
        return
    rise = np.minimum(under - pos[:, ANKLES, 1], 0.0)
    side = np.sqrt(np.maximum(length * length - rise * rise, 0.0)) / np.maximum(flat, _EPS)
    goal = foot * side[..., None]
    goal[..., 1] = rise
    turn = rnp.swing(foot, goal)
    both = np.concatenate([turn, turn], axis=1)  # (n, 4): ankles then toes
    glob[:, ANKLES + TOES] = _where(
        np.tile(turn_ok, 2), both @ glob[:, ANKLES + TOES], glob[:, ANKLES + TOES]
    )
    pos[:, TOES] = _where(turn_ok, pos[:, ANKLES] + _apply(turn, foot), pos[:, TOES])
    _relocal(loc, glob, turn_ok, ANKLES, KNEES)


def _lift(pos: np.ndarray, root: np.ndarray, ground: Ground) -> None:
    """Raise the whole body by the largest depth of a checked joint under the ground (step 4)."""
    checked = pos[:, list(CHECKED_JOINTS)]
    _raise(pos, root, (ground_heights(ground, checked) - checked[..., 1]).max(axis=1))


def _raise(pos: np.ndarray, root: np.ndarray, depth: np.ndarray) -> None:
    """Raise each frame's body by its `depth` (n,) where positive (in place)."""
    lift = np.where(depth > _ROUNDING, depth, 0.0)  # not for the IK's own rounding
    pos[..., 1] += lift[:, None]
    root[:, 1] += lift
