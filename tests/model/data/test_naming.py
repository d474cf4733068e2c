"""Joint-name mapping onto SMPL-22 for each naming family, plus errors and user synonyms."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from model.data.naming import SYNONYMS, load_synonyms, map_joints, normalize_name
from model.skeleton import JOINT_NAMES, PARENTS


def skeleton(pairs: list[tuple[str, str | None]]) -> tuple[list[str], list[int]]:
    names = [n for n, _ in pairs]
    return names, [names.index(p) if p else -1 for _, p in pairs]


def sided(template: list[tuple[str, str | None]], left: str, right: str):
    """Expand '{s}' in names/parents into the left and right copies."""
    out: list[tuple[str, str | None]] = []
    for name, parent in template:
        for s in (left, right) if "{s}" in name else (None,):
            fill = lambda x, s=s: x.replace("{s}", s) if x and s else x  # noqa: E731
            out.append((fill(name), fill(parent)))
    return out


BANDAI = [
    ("joint_Root", None), ("Hips", "joint_Root"), ("Spine", "Hips"), ("Chest", "Spine"),
    ("Neck", "Chest"), ("Head", "Neck"),
    *sided([("Shoulder_{s}", "Chest"), ("UpperArm_{s}", "Shoulder_{s}"),
            ("LowerArm_{s}", "UpperArm_{s}"), ("Hand_{s}", "LowerArm_{s}")], "L", "R"),
    *sided([("UpperLeg_{s}", "Hips"), ("LowerLeg_{s}", "UpperLeg_{s}"),
            ("Foot_{s}", "LowerLeg_{s}"), ("Toes_{s}", "Foot_{s}")], "L", "R"),
]  # fmt: skip
BANDAI_EXPECTED = {
    "pelvis": "Hips", "left_hip": "UpperLeg_L", "right_knee": "LowerLeg_R",
    "left_ankle": "Foot_L", "right_foot": "Toes_R", "spine1": "Spine", "spine3": "Chest",
    "neck": "Neck", "head": "Head", "left_collar": "Shoulder_L", "right_shoulder": "UpperArm_R",
    "left_elbow": "LowerArm_L", "right_wrist": "Hand_R",
    "spine2": "<between spine1 and spine3>",
}  # fmt: skip

CMU_ASF = [
    ("root", None),
    *sided([("{s}hipjoint", "root"), ("{s}femur", "{s}hipjoint"), ("{s}tibia", "{s}femur"),
            ("{s}foot", "{s}tibia"), ("{s}toes", "{s}foot")], "l", "r"),
    ("lowerback", "root"), ("upperback", "lowerback"), ("thorax", "upperback"),
    ("lowerneck", "thorax"), ("upperneck", "lowerneck"), ("head", "upperneck"),
    *sided([("{s}clavicle", "thorax"), ("{s}humerus", "{s}clavicle"), ("{s}radius", "{s}humerus"),
            ("{s}wrist", "{s}radius"), ("{s}hand", "{s}wrist"), ("{s}fingers", "{s}hand"),
            ("{s}thumb", "{s}wrist")], "l", "r"),
]  # fmt: skip
CMU_ASF_EXPECTED = {
    "pelvis": "root", "left_hip": "lfemur", "right_knee": "rtibia", "left_ankle": "lfoot",
    "right_foot": "rtoes", "spine1": "upperback", "spine3": "thorax", "neck": "lowerneck",
    "head": "head", "left_collar": "lclavicle", "right_shoulder": "rhumerus",
    "left_elbow": "lradius", "right_wrist": "rwrist", "spine2": "<between spine1 and spine3>",
}  # fmt: skip

CMU_BVH = [
    ("Hips", None),
    *sided([("{s}HipJoint", "Hips")], "L", "R"),
    *sided([("{s}UpLeg", "Hips"), ("{s}Leg", "{s}UpLeg"), ("{s}Foot", "{s}Leg"),
            ("{s}ToeBase", "{s}Foot")], "Left", "Right"),
    ("LowerBack", "Hips"), ("Spine", "LowerBack"), ("Spine1", "Spine"), ("Neck", "Spine1"),
    ("Neck1", "Neck"), ("Head", "Neck1"),
    *sided([("{s}Shoulder", "Spine1"), ("{s}Arm", "{s}Shoulder"), ("{s}ForeArm", "{s}Arm"),
            ("{s}Hand", "{s}ForeArm"), ("{s}FingerBase", "{s}Hand")], "Left", "Right"),
]  # fmt: skip
CMU_BVH_EXPECTED = {
    "pelvis": "Hips", "left_hip": "LeftUpLeg", "right_knee": "RightLeg", "left_ankle": "LeftFoot",
    "right_foot": "RightToeBase", "spine1": "Spine", "spine3": "Spine1", "neck": "Neck",
    "head": "Head", "left_collar": "LeftShoulder", "right_shoulder": "RightArm",
    "left_elbow": "LeftForeArm", "right_wrist": "RightHand",
}  # fmt: skip

MIXAMO = [
    (f"mixamorig:{n}", f"mixamorig:{p}" if p else None)
    for n, p in [
        ("Hips", None), ("Spine", "Hips"), ("Spine1", "Spine"), ("Spine2", "Spine1"),
        ("Neck", "Spine2"), ("Head", "Neck"), ("HeadTop_End", "Head"),
        *sided([("{s}Shoulder", "Spine2"), ("{s}Arm", "{s}Shoulder"), ("{s}ForeArm", "{s}Arm"),
                ("{s}Hand", "{s}ForeArm"), ("{s}UpLeg", "Hips"), ("{s}Leg", "{s}UpLeg"),
                ("{s}Foot", "{s}Leg"), ("{s}ToeBase", "{s}Foot"), ("{s}Toe_End", "{s}ToeBase")],
               "Left", "Right"),
    ]
]  # fmt: skip
MIXAMO_EXPECTED = {
    "pelvis": "mixamorig:Hips", "left_hip": "mixamorig:LeftUpLeg",
    "right_knee": "mixamorig:RightLeg", "left_ankle": "mixamorig:LeftFoot",
    "right_foot": "mixamorig:RightToeBase", "spine1": "mixamorig:Spine",
    "spine2": "mixamorig:Spine1", "spine3": "mixamorig:Spine2", "neck": "mixamorig:Neck",
    "head": "mixamorig:Head", "left_collar": "mixamorig:LeftShoulder",
    "right_shoulder": "mixamorig:RightArm", "left_wrist": "mixamorig:LeftHand",
}  # fmt: skip

BIPED = [
    ("Bip01", None), ("Bip01 Pelvis", "Bip01"), ("Bip01 Spine", "Bip01 Pelvis"),
    ("Bip01 Spine1", "Bip01 Spine"), ("Bip01 Neck", "Bip01 Spine1"), ("Bip01 Head", "Bip01 Neck"),
    *sided([("Bip01 {s} Thigh", "Bip01 Spine"), ("Bip01 {s} Calf", "Bip01 {s} Thigh"),
            ("Bip01 {s} Foot", "Bip01 {s} Calf"), ("Bip01 {s} Toe0", "Bip01 {s} Foot"),
            ("Bip01 {s} Clavicle", "Bip01 Neck"), ("Bip01 {s} UpperArm", "Bip01 {s} Clavicle"),
            ("Bip01 {s} Forearm", "Bip01 {s} UpperArm"), ("Bip01 {s} Hand", "Bip01 {s} Forearm")],
           "L", "R"),
]  # fmt: skip
BIPED_EXPECTED = {
    "pelvis": "Bip01 Pelvis", "left_hip": "Bip01 L Thigh", "right_knee": "Bip01 R Calf",
    "left_ankle": "Bip01 L Foot", "right_foot": "Bip01 R Toe0", "left_collar": "Bip01 L Clavicle",
    "right_shoulder": "Bip01 R UpperArm", "left_elbow": "Bip01 L Forearm",
    # Biped hangs the clavicles on the neck: the arms branch there, so spine3 is interpolated.
    "spine1": "Bip01 Spine", "spine2": "Bip01 Spine1", "neck": "Bip01 Neck",
    "spine3": "<between spine2 and neck>",
}  # fmt: skip

PREFIXED = [  # "L_Thigh" style (Unity/Unreal-like rigs)
    ("Pelvis", None), ("Spine", "Pelvis"), ("Chest", "Spine"), ("Neck", "Chest"),
    ("Head", "Neck"),
    *sided([("{s}_Thigh", "Pelvis"), ("{s}_Calf", "{s}_Thigh"), ("{s}_Foot", "{s}_Calf"),
            ("{s}_Toe", "{s}_Foot"), ("{s}_UpperArm", "Chest"), ("{s}_Forearm", "{s}_UpperArm"),
            ("{s}_Hand", "{s}_Forearm")], "L", "R"),
]  # fmt: skip
PREFIXED_EXPECTED = {
    "left_hip": "L_Thigh", "right_knee": "R_Calf", "left_ankle": "L_Foot", "right_foot": "R_Toe",
    "left_shoulder": "L_UpperArm", "right_elbow": "R_Forearm", "left_wrist": "L_Hand",
    "left_collar": "<between spine3 and left_shoulder>", "spine1": "Spine", "spine3": "Chest",
}  # fmt: skip


@pytest.mark.parametrize(
    ("pairs", "expected"),
    [
        (BANDAI, BANDAI_EXPECTED),
        (CMU_ASF, CMU_ASF_EXPECTED),
        (CMU_BVH, CMU_BVH_EXPECTED),
        (MIXAMO, MIXAMO_EXPECTED),
        (BIPED, BIPED_EXPECTED),
        (PREFIXED, PREFIXED_EXPECTED),
    ],
    ids=["bandai", "cmu-asf", "cmu-bvh", "mixamo", "biped", "prefixed"],
)
def test_families_map_onto_smpl(pairs, expected) -> None:
    names, parents = skeleton(pairs)
    offsets = np.full((len(names), 3), 0.05)
    for i, name in enumerate(names):  # CMU bones start where their parent ends
        if name.lower() in ("lowerback", "lhipjoint", "rhipjoint"):
            offsets[i] = 0.0
    got = map_joints(names, parents, offsets).describe()
    assert set(got) == set(JOINT_NAMES)
    for joint, source in expected.items():
        assert got[joint] == source, joint


def test_smpl_names_map_to_themselves() -> None:
    got = map_joints(list(JOINT_NAMES), list(PARENTS)).describe()
    assert got == {n: n for n in JOINT_NAMES}


def test_cmu_lowerback_on_the_root_is_not_a_spine_joint() -> None:
    """ASF bones start where their parent ends: lowerback sits on the root (zero offset)."""
    names, parents = skeleton(CMU_ASF)
    offsets = np.full((len(names), 3), 0.1)
    offsets[names.index("lowerback")] = 0.0
    got = map_joints(names, parents, offsets).describe()
    assert got["spine1"] == "upperback"
    offsets[names.index("lowerback")] = 0.1  # a real offset: lowerback becomes spine1
    got = map_joints(names, parents, offsets).describe()
    assert (got["spine1"], got["spine2"]) == ("lowerback", "upperback")


def test_missing_required_joints_are_listed_with_the_source_names() -> None:
    names, parents = skeleton(MIXAMO)
    names[names.index("mixamorig:LeftForeArm")] = "mixamorig:Widget"
    names[names.index("mixamorig:RightToeBase")] = "mixamorig:Gadget"
    with pytest.raises(ValueError, match="left_elbow") as info:
        map_joints(names, parents)
    msg = str(info.value)
    assert "right_foot" in msg and "mixamorig:Widget" in msg and "right_elbow" not in msg


def test_user_synonyms_from_dict_and_files(tmp_path: Path) -> None:
    names, parents = skeleton(MIXAMO)
    names[names.index("mixamorig:LeftForeArm")] = "mixamorig:Widget"
    got = map_joints(names, parents, extra_synonyms={"left_elbow": ["Widget"]}).describe()
    assert got["left_elbow"] == "mixamorig:Widget"
    toml = tmp_path / "syn.toml"
    toml.write_text('[synonyms]\nleft_elbow = ["widget"]\n')
    json_file = tmp_path / "syn.json"
    json_file.write_text(json.dumps({"left_elbow": ["WIDGET"]}))
    for path in (toml, json_file):
        got = map_joints(names, parents, extra_synonyms=load_synonyms(path)).describe()
        assert got["left_elbow"] == "mixamorig:Widget"


def test_user_synonyms_override_builtin_ones() -> None:
    names, parents = skeleton(CMU_ASF)
    got = map_joints(names, parents, extra_synonyms={"left_wrist": ["lhand"]}).describe()
    assert got["left_wrist"] == "lhand"


def test_bad_synonym_files_name_file_and_key(tmp_path: Path) -> None:
    bad_key = tmp_path / "a.json"
    bad_key.write_text(json.dumps({"left_elbo": ["x"]}))
    with pytest.raises(ValueError, match=r"a\.json.*left_elbo"):
        load_synonyms(bad_key)
    bad_value = tmp_path / "b.toml"
    bad_value.write_text('left_elbow = "x"\n')
    with pytest.raises(ValueError, match=r"b\.toml.*left_elbow"):
        load_synonyms(bad_value)
    broken = tmp_path / "c.toml"
    broken.write_text("left_elbow = [\n")
    with pytest.raises(ValueError, match=r"c\.toml"):
        load_synonyms(broken)


SIDE_WORDS = {"left": ["L", "l", "Left", "LEFT", "left"], "right": ["R", "r", "Right", "right"]}


@given(
    side=st.sampled_from(["left", "right"]),
    word=st.sampled_from(sorted({w for ws in SYNONYMS.values() for w in ws if w.isalpha()})),
    style=st.integers(0, 5),
    spelling=st.integers(0, 3),
    namespace=st.sampled_from(["", "mixamorig:", "rig|", "Bip01 "]),
)
def test_spellings_of_one_joint_normalise_alike(side, word, style, spelling, namespace) -> None:
    s = SIDE_WORDS[side][spelling % len(SIDE_WORDS[side])]
    w = word.capitalize() if style % 2 else word
    name = [f"{s}{w.capitalize()}", f"{w}_{s}", f"{s}_{w}", f"{w}.{s}", f"{s} {w}", f"{w}-{s}"][
        style
    ]
    assert normalize_name(namespace + name) == (side, word)


def test_cmu_glued_side_only_before_known_words() -> None:
    assert normalize_name("lfemur") == ("left", "femur")
    assert normalize_name("leftelbow") == ("left", "elbow")
    assert normalize_name("RIGHTKNEE") == ("right", "knee")
    assert normalize_name("rhipjoint") == (None, "rhipjoint")
    assert normalize_name("lowerback") == (None, "lowerback")
    assert normalize_name("joint_Root") == (None, "root")
