"""Recognise the SMPL-22 joints in a source skeleton by name, without a table per file.

Each source name is normalised: namespaces (`mixamorig:`, `a|b`) are cut, the rest is split into
lower-case tokens at separators (space _ - .), camel-case humps and letter/digit borders, noise
tokens (`bip01`, `joint`, `mixamorig`, ...) are dropped, and a side token (`l`, `left`, `r`,
`right`) becomes the side. Glued names (CMU's `lfemur`, `leftelbow`) get their side from a leading
l/r/left/right when the rest is a known body word. The remaining tokens, joined, are the "core"
(`LeftUpLeg` -> left, `upleg`; `Bip01 L Thigh` -> left, `thigh`).

Each SMPL joint has an ordered synonym list of cores. Matching is a greedy one-to-one assignment by
rank (position in the list; user synonyms rank first), so conflicting conventions resolve
themselves: Mixamo's `LeftFoot` is an ankle (rank 1 for ankle) while its `LeftToeBase` is SMPL's
foot (rank 0); Bandai's and Mixamo's `Shoulder` is a collar, SMPL's `left_shoulder` an upper arm.

A joint that sits on its parent (offset under 5 mm: CMU-BVH's `LHipJoint` at the root) is a
placeholder, not a body joint: where a child of it lies on the way to the next matched SMPL joint
(`LeftHip` under `LHipJoint`), that child takes its place. The pelvis is exempt: its position comes
from the root's channels, not from its offset; so are joints that user synonyms name.

The spine is matched by structure, not by name, because exports number it inconsistently (Mixamo's
`Spine1` is SMPL's spine2, CMU-BVH's `Spine1` is the thorax). It lies on the tree path from the
pelvis to the head, whichever way the hierarchy runs (SlimeVR exports hang the body from the head):
spine3 is the path joint where the arms join it; spine1 and spine2 are the first two path joints
strictly between the pelvis and spine3 that do not sit on their parent (CMU's `lowerback` starts at
the root). Where the arms join at the neck (3ds Max Biped, SlimeVR) and three or more such joints
lie below it, the last of them is spine3. An unnamed neck is the first path joint above spine3.

Rigs with generic deform names (Blender Rigify's `DEF-spine.006` is the head) are matched by
structure too: an unnamed pelvis is the joint where the two hips branch, an unnamed head the end of
the longest branch above the arms that holds neither arm. A source that ends at the ankle (no toe
joint: SlimeVR) gives the SMPL foot the ankle's frame (`JointMap.extended`).

SMPL joints left without a source joint (spine1-3, neck, collars) are interpolated along the SMPL
chain between the nearest matched ancestor and descendant (see `JointMap.interpolated`): position
by lerp and frame by slerp at the SMPL rest-length fraction. A required joint with no match raises a
ValueError that names it, the names looked for and the unmatched source joints it could be.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS

# Ordered synonym cores per SMPL joint; sided joints list the side-less core.
SYNONYMS: dict[str, tuple[str, ...]] = {
    "pelvis": ("pelvis", "hips", "hip", "root"),
    "hip": ("upleg", "upperleg", "thigh", "femur", "hip"),
    "knee": ("knee", "leg", "lowerleg", "lowleg", "calf", "shin", "tibia"),
    "ankle": ("ankle", "foot"),
    "foot": ("toebase", "toe", "toes", "toe0", "ball", "foot"),
    # `lowerneck` first: CMU-derived BVHs name both `lowerneck` and, above it, `Neck`.
    "neck": ("lowerneck", "neck", "neck1", "upperneck"),
    "head": ("head",),
    "collar": ("collar", "clavicle", "shoulder"),
    "shoulder": ("upperarm", "arm", "humerus", "shoulder"),
    "elbow": ("forearm", "lowerarm", "lowarm", "elbow", "radius", "ulna"),
    "wrist": ("wrist", "hand"),
}
SIDED = ("hip", "knee", "ankle", "foot", "collar", "shoulder", "elbow", "wrist")
STRUCTURAL = ("spine1", "spine2", "spine3")
OPTIONAL = ("spine1", "spine2", "spine3", "neck", "left_collar", "right_collar")
NOISE_TOKENS = frozenset(
    {"bip", "bip01", "bip001", "mixamorig", "joint", "jnt", "def", "bn", "bone", "valve", "biped"}
)
_SIDE_TOKENS = {"l": "left", "left": "left", "r": "right", "right": "right"}
_SPLIT = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_MIN_OFFSET_M = 0.005  # a source joint closer than this to its parent "sits on" it


def smpl_key(joint: str) -> tuple[str | None, str]:
    """('left'|'right'|None, synonym key) of an SMPL joint name, e.g. left_knee -> (left, knee)."""
    side, _, rest = joint.partition("_")
    return (side, rest) if rest else (None, joint)


def normalize_name(name: str) -> tuple[str | None, str]:
    """(side, core) of a source joint name; see the module docstring."""
    base = re.split(r"[:|]", name)[-1]
    tokens = [t.lower() for part in re.split(r"[\s_.\-]+", base) for t in _SPLIT.findall(part)]
    joined: list[str] = []
    for tok in tokens:  # glue letter+digit pairs back (bip01, toe0, neck1)
        if tok.isdigit() and joined and not joined[-1].isdigit():
            joined[-1] += tok
        else:
            joined.append(tok)
    side = None
    core_tokens = []
    for tok in joined:
        if tok in NOISE_TOKENS or tok.isdigit():
            continue
        if tok in _SIDE_TOKENS and side is None:
            side = _SIDE_TOKENS[tok]
            continue
        core_tokens.append(tok)
    core = "".join(core_tokens)
    if side is None:  # glued side prefix: lfemur, leftelbow, rightknee
        for prefix in ("left", "right", "l", "r"):
            if core.startswith(prefix) and core[len(prefix) :] in _SIDED_WORDS:
                return _SIDE_TOKENS[prefix], core[len(prefix) :]
    return side, core


_SIDED_WORDS = frozenset(w for k in SIDED for w in SYNONYMS[k])


@dataclass(frozen=True)
class JointMap:
    """source[j]: source joint index for SMPL joint j, or None when interpolated or extended.

    interpolated[j] = (ancestor, descendant): matched SMPL joints that j is interpolated between.
    extended[j] = ankle: an SMPL foot that takes its matched ankle's position and frame (the source
    ends at the ankle).
    """

    source: tuple[int | None, ...]
    interpolated: dict[int, tuple[int, int]]
    source_names: tuple[str, ...]
    extended: dict[int, int] = field(default_factory=dict)

    def describe(self) -> dict[str, str]:
        out = {}
        for j, s in enumerate(self.source):
            if s is not None:
                out[JOINT_NAMES[j]] = self.source_names[s]
            elif j in self.extended:
                out[JOINT_NAMES[j]] = f"<from {JOINT_NAMES[self.extended[j]]}>"
            else:
                a, d = self.interpolated[j]
                out[JOINT_NAMES[j]] = f"<between {JOINT_NAMES[a]} and {JOINT_NAMES[d]}>"
        return out


def load_synonyms(path: str | Path) -> dict[str, list[str]]:
    """Extra synonyms from a TOML or JSON file: {smpl_joint: [source names]} (TOML may nest it
    under a [synonyms] table). Source names are matched after normalisation, side included."""
    p = Path(path)
    text = p.read_text()
    try:
        raw = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: cannot parse synonyms: {exc}") from None
    if isinstance(raw, dict) and isinstance(raw.get("synonyms"), dict):
        raw = raw["synonyms"]
    if not isinstance(raw, dict):
        raise ValueError(f"{p}: expected a table of SMPL joint -> list of names")
    out: dict[str, list[str]] = {}
    for key, value in raw.items():
        if key not in JOINT_INDEX:
            raise ValueError(f"{p}: key {key!r} is not an SMPL-22 joint; expected one of "
                             f"{', '.join(JOINT_NAMES)}")  # fmt: skip
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise ValueError(f"{p}: key {key!r} must be a list of strings")
        out[key] = list(value)
    return out


def map_joints(
    names: Sequence[str],
    parents: Sequence[int],
    offsets: np.ndarray | None = None,
    extra_synonyms: Mapping[str, Iterable[str]] | None = None,
) -> JointMap:
    """Match SMPL-22 joints to source joints; ValueError when a required joint has no match."""
    for key in extra_synonyms or {}:
        if key not in JOINT_INDEX:
            raise ValueError(f"extra synonym key {key!r} is not an SMPL-22 joint")
    keys = [normalize_name(n) for n in names]
    tree = list(parents)
    source: list[int | None] = [None] * len(JOINT_NAMES)
    used: set[int] = set()
    pinned: set[int] = set()  # SMPL joints the user's synonyms matched: kept as they are
    for rank, j, s in sorted(_candidates(keys, extra_synonyms or {})):
        if source[j] is None and s not in used:
            source[j] = s
            used.add(s)
            if rank < 0:
                pinned.add(j)
    _step_off_placeholders(source, tree, offsets, used, pinned)
    _match_by_structure(source, tree, used)
    extended = _bare_feet(source, tree)
    required = [n for n in JOINT_NAMES if n not in OPTIONAL and JOINT_INDEX[n] not in extended]
    missing = [n for n in required if source[JOINT_INDEX[n]] is None]
    if missing:
        raise ValueError(_missing_message(missing, list(names), keys, used))
    _map_spine(source, tree, offsets, used)
    _map_neck(source, tree, offsets, used)
    return JointMap(tuple(source), _interpolation_plan(source, extended), tuple(names), extended)


def _candidates(
    keys: list[tuple[str | None, str]], extra: Mapping[str, Iterable[str]]
) -> list[tuple[int, int, int]]:
    """(rank, smpl joint, source joint) for every plausible pair; user synonyms rank -1."""
    out = []
    user = {JOINT_INDEX[k]: {normalize_name(v) for v in vs} for k, vs in extra.items()}
    for j, joint in enumerate(JOINT_NAMES):
        side, key = smpl_key(joint)
        synonyms = SYNONYMS.get(key, ()) if joint not in STRUCTURAL else ()
        for s, (src_side, core) in enumerate(keys):
            if (src_side, core) in user.get(j, set()):
                out.append((-1, j, s))
            elif core in synonyms and src_side == side:
                out.append((synonyms.index(core), j, s))
    return out


def _missing_message(
    missing: list[str], names: list[str], keys: list[tuple[str | None, str]], used: set[int]
) -> str:
    """Each missing SMPL joint with the names looked for and the unmatched joints it could be."""
    parts = []
    for joint in missing:
        side, key = smpl_key(joint)
        looked = "/".join(SYNONYMS.get(key, ()))
        free = [n for s, n in enumerate(names) if s not in used and keys[s][0] in (side, None)]
        more = len(free) - _LISTED
        shown = ", ".join(free[:_LISTED]) + (f" and {more} more" if more > 0 else "")
        where = f" on the {side}" if side else ""
        parts.append(f"{joint} (no joint named {looked}{where}; unmatched: {shown or 'none'})")
    return (
        f"cannot map the source skeleton onto SMPL-22: {'; '.join(parts)}. Name them with "
        "synonyms {smpl_joint: [source names]} (`s2stream data convert --synonyms FILE`)"
    )


_LISTED = 8  # unmatched candidates named per missing joint
_PELVIS, _HEAD, _NECK, _SPINE3 = (JOINT_INDEX[n] for n in ("pelvis", "head", "neck", "spine3"))
_HIPS = (JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"])
_ARMS = (JOINT_INDEX["left_shoulder"], JOINT_INDEX["right_shoulder"])
_FEET = {JOINT_INDEX["left_foot"]: JOINT_INDEX["left_ankle"],
         JOINT_INDEX["right_foot"]: JOINT_INDEX["right_ankle"]}  # fmt: skip
_SMPL_CHILDREN = {j: [k for k, p in enumerate(PARENTS) if p == j] for j in range(len(PARENTS))}


def _ancestors(parents: list[int], i: int) -> list[int]:
    chain = []
    while i >= 0:
        chain.append(i)
        i = parents[i]
    return chain


def _children(parents: list[int], i: int) -> list[int]:
    return [c for c, p in enumerate(parents) if p == i]


def _common_ancestor(parents: list[int], a: int, b: int) -> int | None:
    up_b = set(_ancestors(parents, b))
    return next((i for i in _ancestors(parents, a) if i in up_b), None)


def _tree_path(parents: list[int], a: int, b: int) -> list[int]:
    """Joints on the tree path from a to b, both included ([] if they are not connected)."""
    lca = _common_ancestor(parents, a, b)
    if lca is None:
        return []
    up_a, up_b = _ancestors(parents, a), _ancestors(parents, b)
    return up_a[: up_a.index(lca) + 1] + up_b[: up_b.index(lca)][::-1]


def _on_parent(i: int, offsets: np.ndarray | None) -> bool:
    return offsets is not None and float(np.linalg.norm(offsets[i])) < _MIN_OFFSET_M


def _step_off_placeholders(
    source: list[int | None],
    parents: list[int],
    offsets: np.ndarray | None,
    used: set[int],
    pinned: set[int],
) -> None:
    """A matched joint that sits on its parent gives way to its child on the way to the next
    matched SMPL joint (CMU-BVH: `LHipJoint` at the root -> `LeftHip`); see the module docstring.
    The pelvis and joints matched by the user's synonyms stay."""
    for j, s in enumerate(source):
        if s is None or j == _PELVIS or j in pinned or parents[s] < 0:
            continue
        if not _on_parent(s, offsets):
            continue
        below = [d for k in _SMPL_CHILDREN[j] if (d := source[k]) is not None]
        for c in _children(parents, s):
            toward = any(c in _ancestors(parents, d) for d in below)
            if toward and c not in used and not _on_parent(c, offsets):
                source[j] = c
                used.discard(s)
                used.add(c)
                break


def _match_by_structure(source: list[int | None], parents: list[int], used: set[int]) -> None:
    """An unnamed pelvis: where the hips branch; an unnamed head: the end of the longest branch
    above the arms' common ancestor that holds neither arm (Rigify's `DEF-spine.006`)."""
    hips, arms = [source[j] for j in _HIPS], [source[j] for j in _ARMS]
    if source[_PELVIS] is None and hips[0] is not None and hips[1] is not None:
        pelvis = _common_ancestor(parents, hips[0], hips[1])
        if pelvis is not None and pelvis not in used:
            source[_PELVIS] = pelvis
            used.add(pelvis)
    if source[_HEAD] is None and arms[0] is not None and arms[1] is not None:
        head = _branch_end(parents, arms[0], arms[1])
        if head is not None and head not in used:
            source[_HEAD] = head
            used.add(head)


def _branch_end(parents: list[int], left: int, right: int) -> int | None:
    top = _common_ancestor(parents, left, right)
    if top is None:
        return None
    arm_chains = set(_ancestors(parents, left)) | set(_ancestors(parents, right))
    branches = [c for c in _children(parents, top) if c not in arm_chains]
    if not branches:
        return None
    i = max(branches, key=lambda c: _subtree_size(parents, c))
    while len(kids := _children(parents, i)) == 1:  # follow the chain to a leaf or a fork
        i = kids[0]
    return i


def _subtree_size(parents: list[int], i: int) -> int:
    return sum(i in _ancestors(parents, j) for j in range(len(parents)))


def _bare_feet(source: list[int | None], parents: list[int]) -> dict[int, int]:
    """SMPL feet without a source joint whose matched ankle is a leaf: they take the ankle's."""
    out = {}
    for foot, ankle in _FEET.items():
        a = source[ankle]
        if source[foot] is None and a is not None and not _children(parents, a):
            out[foot] = ankle
    return out


def _map_spine(
    source: list[int | None], parents: list[int], offsets: np.ndarray | None, used: set[int]
) -> None:
    """Fill unmatched spine joints from the source hierarchy (see the module docstring)."""
    pelvis, head = source[_PELVIS], source[_HEAD]
    assert pelvis is not None and head is not None  # required joints, checked by the caller
    path = _tree_path(parents, pelvis, head)
    place = {joint: k for k, joint in enumerate(path)}
    joins = [_join(parents, source[a], place) for a in _ARMS]
    if not path or None in joins:
        return  # the arms do not hang from the pelvis-head path: leave the spine to interpolation
    branch = path[min(k for k in joins if k is not None)]
    if source[_SPINE3] is None and branch != pelvis and branch not in used:
        source[_SPINE3] = branch
        used.add(branch)
    mapped = source[_SPINE3]
    top = branch if mapped is None else mapped
    below_top = _tree_path(parents, pelvis, top)[1:-1]
    between = [i for i in below_top if _free(i, parents, offsets, used)]
    for joint, cand in zip(("spine1", "spine2"), between, strict=False):
        if source[JOINT_INDEX[joint]] is None:
            source[JOINT_INDEX[joint]] = cand
            used.add(cand)
    if source[_SPINE3] is None and len(between) > 2:  # the arms join at the neck
        source[_SPINE3] = between[-1]
        used.add(between[-1])


def _map_neck(
    source: list[int | None], parents: list[int], offsets: np.ndarray | None, used: set[int]
) -> None:
    """An unnamed neck: the first free joint on the path from spine3 up to the head."""
    spine3, head = source[_SPINE3], source[_HEAD]
    if source[_NECK] is not None or spine3 is None or head is None:
        return
    above = [i for i in _tree_path(parents, spine3, head)[1:-1] if _free(i, parents, offsets, used)]
    if above:
        source[_NECK] = above[0]
        used.add(above[0])


def _free(i: int, parents: list[int], offsets: np.ndarray | None, used: set[int]) -> bool:
    """Can stand in for a structural joint: unmatched, not the root, not sitting on its parent."""
    return parents[i] >= 0 and i not in used and not _on_parent(i, offsets)


def _join(parents: list[int], joint: int | None, place: dict[int, int]) -> int | None:
    """Position on the path where the chain from `joint` up to the root first meets it."""
    while joint is not None and joint >= 0:
        if joint in place:
            return place[joint]
        joint = parents[joint]
    return None


_MAIN_CHILD = {0: 3, 3: 6, 6: 9, 9: 12, 12: 15, 13: 16, 14: 17}


def _interpolation_plan(
    source: list[int | None], extended: dict[int, int]
) -> dict[int, tuple[int, int]]:
    plan = {}
    for j, s in enumerate(source):
        if s is not None or j in extended:
            continue
        a = PARENTS[j]
        while source[a] is None:
            a = PARENTS[a]
        d = _MAIN_CHILD[j]
        while source[d] is None:
            d = _MAIN_CHILD[d]
        plan[j] = (a, d)
    return plan
