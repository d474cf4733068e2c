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

The spine is matched by structure, not by name, because exports number it inconsistently (Mixamo's
`Spine1` is SMPL's spine2, CMU-BVH's `Spine1` is the thorax): spine3 is the source joint where the
head and both arms branch (their lowest common ancestor); spine1 and spine2 are the first two source
joints strictly between the pelvis and spine3 that do not sit on their parent (CMU's `lowerback`
starts at the root). SMPL joints left without a source joint (spine1-3, neck, collars) are
interpolated along the SMPL chain between the nearest matched ancestor and descendant (see
`JointMap.interpolated`): position by lerp and frame by slerp at the SMPL rest-length fraction.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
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
    "neck": ("neck", "lowerneck", "neck1", "upperneck"),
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
    """source[j]: source joint index for SMPL joint j, or None when interpolated.

    interpolated[j] = (ancestor, descendant): matched SMPL joints that j is interpolated between.
    """

    source: tuple[int | None, ...]
    interpolated: dict[int, tuple[int, int]]
    source_names: tuple[str, ...]

    def describe(self) -> dict[str, str]:
        out = {}
        for j, s in enumerate(self.source):
            if s is not None:
                out[JOINT_NAMES[j]] = self.source_names[s]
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
    source: list[int | None] = [None] * len(JOINT_NAMES)
    used: set[int] = set()
    for _rank, j, s in sorted(_candidates(keys, extra_synonyms or {})):
        if source[j] is None and s not in used:
            source[j] = s
            used.add(s)
    required = [n for n in JOINT_NAMES if n not in OPTIONAL]
    missing = [n for n in required if source[JOINT_INDEX[n]] is None]
    if missing:
        raise ValueError(
            f"cannot find SMPL joints {', '.join(missing)} in the source skeleton; source joints: "
            f"{', '.join(names)} (add synonyms to map them)"
        )
    _map_spine(source, list(parents), offsets, used)
    return JointMap(tuple(source), _interpolation_plan(source), tuple(names))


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


def _ancestors(parents: list[int], i: int) -> list[int]:
    chain = []
    while i >= 0:
        chain.append(i)
        i = parents[i]
    return chain


def _map_spine(
    source: list[int | None], parents: list[int], offsets: np.ndarray | None, used: set[int]
) -> None:
    """Fill unmatched spine joints from the source hierarchy (see the module docstring)."""
    pelvis, head = source[JOINT_INDEX["pelvis"]], source[JOINT_INDEX["head"]]
    arms = [source[JOINT_INDEX["left_shoulder"]], source[JOINT_INDEX["right_shoulder"]]]
    assert pelvis is not None and head is not None  # required joints, checked by the caller
    common = set(_ancestors(parents, head))
    for a in arms:
        assert a is not None
        common &= set(_ancestors(parents, a))
    lca = max(common, default=-1)  # parents[i] < i: the deepest common ancestor has the top index
    chain = _ancestors(parents, lca)
    if pelvis not in chain:
        return  # the body does not hang below the pelvis: leave the spine to interpolation
    s3 = JOINT_INDEX["spine3"]
    if source[s3] is None and lca != pelvis and lca not in used:
        source[s3] = lca
        used.add(lca)
    mapped = source[s3]
    top = lca if mapped is None else mapped
    between = [i for i in reversed(_ancestors(parents, top)) if i not in (pelvis, top)]
    between = [i for i in between if i > pelvis and i not in used and not _on_parent(i, offsets)]
    for joint, cand in zip(("spine1", "spine2"), between, strict=False):
        if source[JOINT_INDEX[joint]] is None:
            source[JOINT_INDEX[joint]] = cand
            used.add(cand)


def _on_parent(i: int, offsets: np.ndarray | None) -> bool:
    return offsets is not None and float(np.linalg.norm(offsets[i])) < _MIN_OFFSET_M


_MAIN_CHILD = {0: 3, 3: 6, 6: 9, 9: 12, 12: 15, 13: 16, 14: 17}


def _interpolation_plan(source: list[int | None]) -> dict[int, tuple[int, int]]:
    plan = {}
    for j, s in enumerate(source):
        if s is not None:
            continue
        a = PARENTS[j]
        while source[a] is None:
            a = PARENTS[a]
        d = _MAIN_CHILD[j]
        while source[d] is None:
            d = _MAIN_CHILD[d]
        plan[j] = (a, d)
    return plan
