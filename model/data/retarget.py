"""Retargeting a `MocapClip` onto SMPL-22 from its global joint positions and rotations.

1. Proxy: for every SMPL joint, the matched source joint's world position and frame (`naming`);
   unmatched optional joints are interpolated between matched neighbours (lerp / slerp at the SMPL
   rest-length fraction); a foot of a source that ends at the ankle takes the ankle's.
2. Per joint, one constant offset C_j per clip: the rotation that best maps the SMPL rest
   directions of the joint (its bone, and a second anatomical direction that fixes the twist) onto
   the same directions seen in the source joint's own frame, over all frames (weighted Kabsch).
   Second directions: body left for the spine, neck and head; torso up for the collars; the knee's
   or elbow's hinge axis for legs and arms (`HINGES`; body left / torso up as a weak fallback for
   limbs that never bend); the shin for ankles and feet.
3. Per frame: joints with one child take R_src·C_j, then the smallest swing that puts the bone
   exactly on the source bone (so every SMPL bone points where the source bone points, and the twist
   is the source joint's). Joints with several children (pelvis, spine3) take the Wahba best fit of
   their child bones, the spine child weighted most (see `MULTI_CHILD`). Leaves (head, wrists,
   feet) take R_src·C_j with C_j chosen so that their local rotation is the identity on average
   (a forearm's twist makes bone directions a poor guide for a hand): tracker orientations equal
   the source's head/hand orientations up to one constant per clip. An ankle whose foot is
   extended from it (no toe joint) is treated as a leaf too: it has no bone of its own to follow.
4. Root translation = source pelvis position (optionally scaled to the SMPL body's height); local
   rotations from `global_to_local`.
The source is first resampled to `target_fps` (world positions lerped, rotations slerped), so the
bones match the source exactly at every output frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

import numpy as np

from model import rotations_np as rot
from model.data.clip import SmplClip
from model.data.mocap import MocapClip
from model.data.naming import JointMap, map_joints
from model.data.resample import resample_mocap
from model.skeleton import (
    JOINT_NAMES,
    NUM_JOINTS,
    PARENTS,
    Body,
    BodyName,
    global_to_local,
    load_body,
)

Positions = np.ndarray  # (..., 22, 3)
Direction = Callable[[Positions], np.ndarray]  # (..., 22, 3) -> (..., 3)

# Joints with several children: (main child, left child, right child). The Wahba fit uses the main
# bone (weight 2), the line from the right to the left child (1: it fixes the yaw) and the side
# bones themselves (0.5 each). Where the two side children coincide in the source (CMU's clavicles
# both start at the thorax's end, SlimeVR's too) the line between the next joints out (shoulders;
# knees for hips) stands in.
MULTI_CHILD = {0: (3, 1, 2), 9: (12, 13, 14)}
_NEXT_OUT = {1: 4, 2: 5, 13: 16, 14: 17}
_MIN_SIDE_LINE_M = 0.02
LEAVES = (10, 11, 15, 20, 21)
_EPS = 1e-9


def _bone(a: int, b: int) -> Direction:
    """Unit direction a -> b (zero where the two joints coincide)."""
    return lambda p: _unit(p[..., b, :] - p[..., a, :])


def _bend(a: int, b: int, c: int) -> Direction:
    """Bend axis of the chain a-b-c (|axis| = sin of the bend: straight limbs weigh nothing)."""

    def f(p: Positions) -> np.ndarray:
        u, v = _unit(p[..., b, :] - p[..., a, :]), _unit(p[..., c, :] - p[..., b, :])
        return np.cross(u, v)

    return f


_LEFT_BODY = _bone(2, 1)  # right hip -> left hip
_LEFT_CHEST = _bone(17, 16)  # right shoulder -> left shoulder
_TORSO_UP = _bone(9, 12)  # spine3 -> neck
_X, _Y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])

# joint -> (primary bone, [(second direction, its SMPL rest value or None = from rest, weight)])
_Spec = tuple[Direction, list[tuple[Direction, np.ndarray | None, float]]]


# Hinges: (upper joint, lower joint, SMPL hinge axis). A knee bends about +X; an elbow, in the
# palms-down T-pose, swings the forearm forward: about -Y (left) / +Y (right). Where the source
# really bends a hinge, its axis comes from the joints' relative rotations (exact for a hinge,
# whatever the bone geometry) instead of the bend of the bones (`_bend`, the fallback).
HINGES = {1: (1, 4, _X), 4: (1, 4, _X), 2: (2, 5, _X), 5: (2, 5, _X),
          16: (16, 18, -_Y), 18: (16, 18, -_Y), 17: (17, 19, _Y), 19: (17, 19, _Y)}  # fmt: skip
_MIN_HINGE_RAD = np.radians(5.0)  # r.m.s. bend below this: too little motion to find the axis


def _specs() -> dict[int, _Spec]:
    specs: dict[int, _Spec] = {}
    for j in (3, 6, 12):
        specs[j] = (_bone(j, {3: 6, 6: 9, 12: 15}[j]), [(_LEFT_CHEST, None, 1.0)])
    for collar, shoulder in ((13, 16), (14, 17)):
        specs[collar] = (_bone(collar, shoulder), [(_TORSO_UP, None, 1.0)])
    for hip, knee, ankle, foot in ((1, 4, 7, 10), (2, 5, 8, 11)):  # leaves (feet) need no spec
        bend = _bend(hip, knee, ankle)  # a bent knee's axis points to the body's left (+X)
        specs[hip] = (_bone(hip, knee), [(bend, _X, 1.0), (_LEFT_BODY, None, 0.1)])
        specs[knee] = (_bone(knee, ankle), [(bend, _X, 1.0), (_LEFT_BODY, None, 0.1)])
        specs[ankle] = (_bone(ankle, foot), [(_bone(ankle, knee), None, 1.0)])
    for sh, el, wr, sign in ((16, 18, 20, 1.0), (17, 19, 21, -1.0)):
        # T-pose, palms down: the elbow bends the forearm forward, about -Y (left) / +Y (right).
        bend, axis = _bend(sh, el, wr), -sign * _Y
        for j, primary in ((sh, _bone(sh, el)), (el, _bone(el, wr))):
            specs[j] = (primary, [(bend, axis, 1.0), (_TORSO_UP, _Y, 0.1)])
    return specs


SPECS = _specs()


def retarget(
    clip: MocapClip,
    *,
    body: BodyName | Body = "neutral",
    normalize_height: bool | float = False,
    target_fps: float = 30.0,
    extra_synonyms: Mapping[str, Iterable[str]] | None = None,
) -> SmplClip:
    """`clip` on the SMPL-22 body; see the module docstring for the method."""
    smpl = load_body(body) if isinstance(body, str) else body
    _check(clip)
    source_fps = clip.fps
    clip = resample_mocap(clip, target_fps)
    jmap = map_joints(clip.joint_names, clip.parents, clip.offsets, extra_synonyms)
    pos, frames = proxy(clip, jmap, smpl)
    rest = smpl.rest_joints
    # An SMPL-22 source (AMASS) already has SMPL joint frames: its offsets are the identity, and
    # estimating them from the clip would only add twist noise to ground-truth rotations.
    smpl_frames = list(clip.joint_names) == list(JOINT_NAMES)
    leaves = set(LEAVES) | set(jmap.extended.values())
    g = np.empty_like(frames)
    for j in range(NUM_JOINTS):
        if j in MULTI_CHILD:
            g[:, j] = _wahba_children(j, pos, rest)
        elif smpl_frames:
            g[:, j] = _from_source_frame(j, pos, frames[:, j], rest)
        elif j in leaves:  # on average, the leaf's local rotation is the identity
            c = _mean_rotation(np.swapaxes(frames[:, j], -1, -2) @ g[:, PARENTS[j]])
            g[:, j] = frames[:, j] @ c
        else:
            c = _offset_rotation(j, pos, frames, rest)
            g[:, j] = _from_source_frame(j, pos, frames[:, j] @ c, rest)
    src_height = smpl.height * _chain_length(pos) / _chain_length(rest[None])
    scale = _height_scale(normalize_height, smpl, src_height)
    local = rot.matrix_to_quat(global_to_local(g))
    out = SmplClip(
        local_quat=local,
        root_translation=pos[:, 0] * scale,
        offsets=smpl.offsets,
        fps=float(clip.fps),
        name=clip.name,
        meta={
            "source_format": clip.source_format,
            "source_fps": f"{source_fps:g}",
            "body": smpl.name,
            "source_height_m": f"{src_height:.4f}",
            "root_scale": f"{scale:.6f}",
            **{f"map.{k}": v for k, v in jmap.describe().items()},
        },
    )
    return out


def proxy(clip: MocapClip, jmap: JointMap, smpl: Body) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, 22, 3) and frames (T, 22, 3, 3) of the source at the SMPL joints."""
    t = clip.num_frames
    pos = np.zeros((t, NUM_JOINTS, 3))
    frames = np.zeros((t, NUM_JOINTS, 3, 3))
    for j, s in enumerate(jmap.source):
        if s is not None:
            pos[:, j] = clip.global_positions[:, s]
            frames[:, j] = clip.global_rotations[:, s]
    for j in sorted(jmap.interpolated):  # parents first: ancestors are ready when needed
        a, d = jmap.interpolated[j]
        f = _rest_fraction(smpl.rest_joints, a, j, d)
        pos[:, j] = (1.0 - f) * pos[:, a] + f * pos[:, d]
        qa, qd = rot.matrix_to_quat(frames[:, a]), rot.matrix_to_quat(frames[:, d])
        frames[:, j] = rot.quat_to_matrix(rot.quat_slerp(qa, qd, f))
    for j, a in jmap.extended.items():  # a foot at its ankle: only the ankle's frame is known
        pos[:, j], frames[:, j] = pos[:, a], frames[:, a]
    return pos, frames


def _rest_fraction(rest: np.ndarray, a: int, j: int, d: int) -> float:
    """How far j lies from a towards d along the SMPL rest chain."""

    def length(lo: int, hi: int) -> float:
        total, i = 0.0, hi
        while i != lo:
            total += float(np.linalg.norm(rest[i] - rest[PARENTS[i]]))
            i = PARENTS[i]
        return total

    return length(a, j) / max(length(a, d), _EPS)


def _offset_rotation(j: int, pos: np.ndarray, frames: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """C_j: the constant that best maps joint j's SMPL rest directions onto the same directions
    seen in the source joint's frame, over the whole clip (weighted Kabsch; bone weighted 10)."""
    primary, seconds = SPECS[j]
    frame = frames[:, j]
    rest_dirs = [primary(rest)] + [r if r is not None else d(rest) for d, r, _ in seconds]
    src_dirs = [primary(pos)] + [d(pos) for d, _, _ in seconds]
    local = [np.einsum("tji,tj->ti", frame, s) for s in src_dirs]  # in the joint's frame
    weights = [10.0] + [w for _, _, w in seconds]
    hinge = _hinge_axis(j, frames, local[1]) if j in HINGES else None
    if hinge is not None:  # replaces the bend of the bones, frame by frame
        local[1] = np.broadcast_to(hinge, local[1].shape)
    b = np.zeros((3, 3))
    for a, s, w in zip(rest_dirs, local, weights, strict=True):
        b += w * np.einsum("ti,j->ij", s, _unit(a))
    return _kabsch(b)


def _hinge_axis(j: int, frames: np.ndarray, bend_local: np.ndarray) -> np.ndarray | None:
    """The hinge's axis in joint j's source frame, or None when the clip hardly bends it.

    With rel(t) = R_upper^T R_lower, the rotations rel(t) rel(0)^T (in the upper frame) and
    rel(0)^T rel(t) (in the lower frame) all turn about the hinge axis; their principal axis is it.
    The sign follows the bend of the bones (`bend_local`, same frame).
    """
    upper, lower, _ = HINGES[j]
    rel = np.swapaxes(frames[:, upper], -1, -2) @ frames[:, lower]
    ref = rel[:1]
    turn = rel @ np.swapaxes(ref, -1, -2) if j == upper else np.swapaxes(ref, -1, -2) @ rel
    v = rot.matrix_to_axis_angle(turn)
    spread, vectors = np.linalg.eigh(v.T @ v / len(v))
    if np.sqrt(max(spread[-1], 0.0)) < _MIN_HINGE_RAD:
        return None
    axis = vectors[:, -1]
    return axis if float(axis @ bend_local.sum(0)) >= 0 else -axis


def _from_source_frame(j: int, pos: np.ndarray, g: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Global rotation of a one-child joint or a leaf from g = R_src·C_j: leaves keep it, others
    get the smallest per-frame swing that lays their bone exactly on the source bone."""
    if j in LEAVES:  # SMPL-22 sources: leaves keep their own frame
        return g
    primary, _ = SPECS[j]
    bone = primary(pos)
    pred = np.einsum("tij,j->ti", g, primary(rest))
    ok = np.linalg.norm(bone, axis=-1) > _EPS
    swing = np.broadcast_to(np.eye(3), g.shape).copy()
    if ok.any():
        swing[ok] = rot.rotation_between(pred[ok], bone[ok])
    return swing @ g


def _wahba_children(j: int, pos: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Per-frame best rotation taking the SMPL rest child bones onto the source's."""
    main, left, right = MULTI_CHILD[j]
    line = (right, left)
    if np.linalg.norm(pos[:, left] - pos[:, right], axis=-1).mean() < _MIN_SIDE_LINE_M:
        line = (_NEXT_OUT[right], _NEXT_OUT[left])
    pairs = [((j, main), 2.0), (line, 1.0), ((j, left), 0.5), ((j, right), 0.5)]
    b = np.zeros((pos.shape[0], 3, 3))
    for (a, c), w in pairs:
        b += w * np.einsum("ti,j->tij", _unit(pos[:, c] - pos[:, a]), _unit(rest[c] - rest[a]))
    return _kabsch(b)


def _mean_rotation(r: np.ndarray) -> np.ndarray:
    """Chordal mean of rotations (T, 3, 3): the rotation nearest their average matrix."""
    return _kabsch(r.sum(0))


def _kabsch(b: np.ndarray) -> np.ndarray:
    """Rotation R maximising tr(R^T B), B = sum w s a^T (so R a ~ s); batched over leading axes."""
    u, _, vt = np.linalg.svd(b)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones((*b.shape[:-2], 3))
    fix[..., 2] = d
    return (u * fix[..., None, :]) @ vt


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, _EPS)


def _chain_length(p: np.ndarray) -> float:
    """Mean ankle-knee-hip length (both legs) plus the pelvis-to-head spine: a height proxy."""

    def seg(a: int, b: int) -> float:
        return float(np.linalg.norm(p[:, b] - p[:, a], axis=-1).mean())

    legs = 0.5 * sum(seg(h, k) + seg(k, a) for h, k, a in ((1, 4, 7), (2, 5, 8)))
    return legs + sum(seg(PARENTS[j], j) for j in (3, 6, 9, 12, 15))


def _height_scale(normalize: bool | float, smpl: Body, src_height: float) -> float:
    if normalize is False:
        return 1.0
    target = smpl.height if normalize is True else float(normalize)
    if not target > 0:
        raise ValueError(f"normalize_height must be True or a positive height, got {normalize}")
    return target / max(src_height, _EPS)


def _check(clip: MocapClip) -> None:
    t, j = clip.num_frames, len(clip.joint_names)
    if t < 1:
        raise ValueError(f"{clip.name}: no frames to retarget")
    if clip.global_positions.shape != (t, j, 3) or clip.global_rotations.shape != (t, j, 3, 3):
        raise ValueError(
            f"{clip.name}: positions {clip.global_positions.shape} / rotations "
            f"{clip.global_rotations.shape} do not match {j} joints"
        )
    if not (np.isfinite(clip.global_positions).all() and np.isfinite(clip.global_rotations).all()):
        raise ValueError(f"{clip.name}: non-finite joint positions or rotations")
