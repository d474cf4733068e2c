"""ASF/AMC reader: a hand-computed skeleton and motion (CRLF and LF), real CMU 02_01, bad input."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from model.data.asf_amc import (
    amc_forward_kinematics,
    fixed_axes_euler,
    parse_amc,
    parse_asf,
    read_amc,
)

# `length 0.0254`: one unit is 1/0.0254 inch = 1 m, so the expected values below are in metres.
ASF = """# hand-made test skeleton
:version 1.10
:name test
:units
  mass 1.0
  length 0.0254
  angle deg
:documentation
  three bones in a chain
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 0 1 0
     length 1
     axis 0 0 0 XYZ
     dof rx ry rz
     limits (-180 180)
            (-180 180)
            (-180 180)
  end
  begin
     id 2
     name b
     direction 1 0 0
     length 2
     axis 0 0 90 XYZ
     dof rx
     limits (-180 180)
  end
  begin
     id 3
     name c
     direction 0 0 1
     length 1
     axis 0 0 0 XYZ
  end
:hierarchy
  begin
    root a
    a b
    b c
  end
"""

AMC = """#!OML:ASF test.asf
:FULLY-SPECIFIED
:DEGREES
1
root 0 0 0 0 0 0
a 0 0 0
b 0
2
root 1 2 3 0 90 0
a 0 0 90
b 90
3
root 0 0 0 0 0 0
a 90 90 0
b 0
"""

RX = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
RY = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
RZ = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])


def write_pair(tmp_path: Path, asf: str = ASF, amc: str = AMC, newline: str = "\n") -> Path:
    (tmp_path / "07.asf").write_bytes(asf.replace("\n", newline).encode())
    path = tmp_path / "07_01.amc"
    path.write_bytes(amc.replace("\n", newline).encode())
    return path


@pytest.mark.parametrize("newline", ["\n", "\r\n"], ids=["LF", "CRLF"])
def test_hand_computed_motion(tmp_path: Path, newline: str) -> None:
    clip = read_amc(write_pair(tmp_path, newline=newline))
    assert clip.joint_names == ["root", "a", "b", "c"]
    assert clip.parents == [-1, 0, 1, 2]
    assert clip.fps == 120.0 and clip.num_frames == 3
    assert float(clip.meta["length_scale"]) == pytest.approx(1.0)
    # Rest offsets: each joint sits at its parent bone's end.
    np.testing.assert_allclose(clip.offsets, [[0, 0, 0], [0, 0, 0], [0, 1, 0], [2, 0, 0]])
    pos, rot = clip.global_positions, clip.global_rotations
    # Frame 1: rest pose; joints are bone STARTS, so c (the leaf) is at b's end.
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, 0, 0], [0, 1, 0], [2, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(rot[0], np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-12)
    # Frame 2: root at (1,2,3) turned Ry(90); a adds Rz(90), so a's direction (0,1,0) becomes
    # Ry Rz (0,1,0) = (0,0,1) → b starts at (1,2,4). b's frame C = Rz(90), so its rx = 90 turns
    # about C·x = +Y: L_b = Ry(90), and its direction 2·(1,0,0) becomes (-2,0,0) → c at (-1,2,4).
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [1, 2, 3], [1, 2, 4], [-1, 2, 4]], atol=1e-12)
    np.testing.assert_allclose(rot[1, 0], RY, atol=1e-12)
    np.testing.assert_allclose(rot[1, 1], RY @ RZ, atol=1e-12)
    np.testing.assert_allclose(rot[1, 2], RY @ RZ @ RY, atol=1e-12)
    np.testing.assert_allclose(rot[1, 3], rot[1, 2], atol=1e-12)
    # Frame 3: a's (rx, ry) = (90, 90) about fixed axes, X first: M = Ry(90) @ Rx(90);
    # (0,1,0) → (1,0,0) → b at (1,0,0); b's direction 2·(1,0,0) → (0,0,-2) → c at (1,0,-2).
    np.testing.assert_allclose(pos[2], [[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, -2]], atol=1e-12)
    np.testing.assert_allclose(rot[2, 1], RY @ RX, atol=1e-12)


def test_radians_in_asf_and_amc(tmp_path: Path) -> None:
    degrees = read_amc(write_pair(tmp_path))
    half_pi = repr(np.pi / 2)
    asf = ASF.replace("angle deg", "angle rad").replace(
        "axis 0 0 90 XYZ", f"axis 0 0 {half_pi} XYZ"
    )
    amc = AMC.replace(":DEGREES", ":RADIANS").replace(" 90", f" {half_pi}")
    (tmp_path / "rad").mkdir()
    radians = read_amc(write_pair(tmp_path / "rad", asf=asf, amc=amc))
    np.testing.assert_allclose(radians.global_positions, degrees.global_positions, atol=1e-12)
    np.testing.assert_allclose(radians.global_rotations, degrees.global_rotations, atol=1e-12)


def test_fixed_axes_euler_order() -> None:
    np.testing.assert_allclose(
        fixed_axes_euler(np.array([90.0, 90, 0]), "XYZ"), RY @ RX, atol=1e-12
    )
    np.testing.assert_allclose(
        fixed_axes_euler(np.array([90.0, 90, 0]), "ZYX"), RY @ RZ, atol=1e-12
    )


def test_cmu_length_unit_gzip_fps_and_units_override(tmp_path: Path) -> None:
    path = write_pair(tmp_path, asf=ASF.replace("length 0.0254", "length 0.45"))
    gz = tmp_path / "07_02.amc.gz"
    gz.write_bytes(gzip.compress(AMC.encode()))
    clip = read_amc(gz, fps=60.0)
    assert clip.name == "07_02" and clip.fps == 60.0
    assert float(clip.meta["length_scale"]) == pytest.approx(0.056444, abs=1e-6)
    np.testing.assert_allclose(clip.global_positions[1, 3], np.array([-1, 2, 4]) * 0.0254 / 0.45)
    inches = read_amc(path, units="in")
    np.testing.assert_allclose(inches.global_positions[1, 3], np.array([-1, 2, 4]) * 0.0254)
    # An explicit asf= wins over the subject-prefix lookup.
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "skel.asf").write_text(ASF)
    moved = other / "walk.amc"
    moved.write_text(AMC)
    assert read_amc(moved, asf=other / "skel.asf").num_frames == 3


def _edit(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


def _line_of(text: str, line: str, nth: int = 1) -> int:
    """1-based number of the nth line whose stripped text is `line`."""
    hits = [i for i, ln in enumerate(text.splitlines(), 1) if ln.strip() == line]
    return hits[nth - 1]


def _case(name: str, text: str, at: str, needle: str, nth: int = 1) -> tuple[str, str, int, str]:
    return name, text, _line_of(text, at, nth), needle


AMC_CASES = [
    _case("unknown bone", _edit(AMC, "b 90", "zz 90"), "zz 90", "unknown bone 'zz'"),
    _case("value count", _edit(AMC, "a 0 0 90", "a 0 90"), "a 0 90", "2 values, expected 3"),
    _case("nan", _edit(AMC, "b 90", "b nan"), "b nan", "non-finite"),
    _case("inf", _edit(AMC, "a 0 0 90", "a 0 inf 90"), "a 0 inf 90", "non-finite"),
    _case("text", _edit(AMC, "b 90", "b ninety"), "b ninety", "not a number"),
    _case(
        "missing bone",
        _edit(AMC, "a 90 90 0\nb 0\n", "a 90 90 0\n"),
        "3",
        "no line for bones ['b']",
    ),
    _case("frame jump", _edit(AMC, "\n3\n", "\n5\n"), "5", "frame number 5 after 2"),
    _case("twice", _edit(AMC, "b 90", "b 90\nb 90"), "b 90", "twice", nth=2),
    _case("before frame", _edit(AMC, ":DEGREES\n1", ":DEGREES\nb 0\n1"), "b 0", "before"),
    _case("no frames", ":FULLY-SPECIFIED\n:DEGREES\n", ":DEGREES", "no frames"),
]


@pytest.mark.parametrize(
    ("case", "amc", "line", "needle"), AMC_CASES, ids=[c[0] for c in AMC_CASES]
)
def test_malformed_amc_names_file_and_line(
    tmp_path: Path, case: str, amc: str, line: int, needle: str
) -> None:
    path = write_pair(tmp_path, amc=amc)
    with pytest.raises(ValueError) as info:
        read_amc(path)
    assert str(info.value).startswith(f"{path}:{line}: "), str(info.value)
    assert needle in str(info.value), str(info.value)


CUT = ASF[: ASF.index("direction 0 0 1") + len("direction 0 0 1\n")]
ASF_CASES = [
    _case("hierarchy unknown", _edit(ASF, "    b c\n", "    b d\n"), "b d", "unknown bone 'd'"),
    _case("two parents", _edit(ASF, "    b c\n", "    b c\n    a c\n"), "a c", "second parent"),
    _case("not linked", _edit(ASF, "    b c\n", ""), "name c", "not linked to root"),
    _case("bad dof", _edit(ASF, "dof rx\n", "dof rx l\n"), "dof rx l", "unsupported dof"),
    _case(
        "direction", _edit(ASF, "direction 1 0 0", "direction 1 0"), "direction 1 0", "3 numbers"
    ),
    _case("nan length", _edit(ASF, "length 2", "length nan"), "length nan", "non-finite"),
    _case("axis order", _edit(ASF, "0 0 90 XYZ", "0 0 90 XYW"), "axis 0 0 90 XYW", "permutation"),
    _case("no axis", _edit(ASF, "     axis 0 0 90 XYZ\n", ""), "end", "no 'axis'", nth=2),
    _case("angle unit", _edit(ASF, "angle deg", "angle grad"), "angle grad", "deg or rad"),
    _case("truncated", CUT, "direction 0 0 1", "file ends inside a bone block"),
    _case(
        "open begin",
        _edit(ASF, "(-180 180)\n  end\n  begin\n     id 3", "\n  begin\n     id 3"),
        "begin",
        "before the previous",
        nth=3,
    ),
]


@pytest.mark.parametrize(
    ("case", "asf", "line", "needle"), ASF_CASES, ids=[c[0] for c in ASF_CASES]
)
def test_malformed_asf_names_file_and_line(
    tmp_path: Path, case: str, asf: str, line: int, needle: str
) -> None:
    path = write_pair(tmp_path, asf=asf)
    with pytest.raises(ValueError) as info:
        read_amc(path)
    assert str(info.value).startswith(f"{tmp_path / '07.asf'}:{line}: "), str(info.value)
    assert needle in str(info.value), str(info.value)


def test_missing_asf_names_what_was_looked_for(tmp_path: Path) -> None:
    path = tmp_path / "09_03.amc.gz"
    path.write_bytes(gzip.compress(AMC.encode()))
    with pytest.raises(ValueError, match=r"09_03\.amc\.gz: missing ASF skeleton: .*09\.asf"):
        read_amc(path)
    with pytest.raises(ValueError, match="missing ASF skeleton"):
        read_amc(path, asf=tmp_path / "nope.asf")


@pytest.mark.shared_data
def test_real_cmu_02_01_walk(shared_data: Path) -> None:
    clip = read_amc(shared_data / "mocap" / "cmu-02" / "02_01.amc.gz")
    assert clip.fps == 120.0 and clip.num_frames == 343
    assert len(clip.joint_names) == 31 and clip.joint_names[0] == "root"
    assert all(p < i for i, p in enumerate(clip.parents))
    assert float(clip.meta["length_scale"]) == pytest.approx(0.056444, abs=1e-6)
    pos = clip.global_positions
    y = pos[..., 1]
    # 'head' is where the head bone starts (top of the neck); toes are the lowest joints.
    neck_top = y[:, clip.index("head")] - y.min(axis=1)
    assert 1.35 < neck_top.mean() < 1.9
    hips = y[:, clip.index("lfemur")]
    ankles = np.minimum(y[:, clip.index("lfoot")], y[:, clip.index("rfoot")])
    assert (y[:, clip.index("head")] > hips).all() and (hips > ankles).all()
    assert y.min() > -0.05  # the floor of this capture is at y ≈ 0
    # A walk: about 3 m of travel, the pelvis height steady.
    travel = np.linalg.norm(pos[-1, 0, [0, 2]] - pos[0, 0, [0, 2]])
    assert 2.0 < travel < 5.0
    assert np.ptp(pos[:, 0, 1]) < 0.15
    # Rigid bones: the femur length is the same in every frame.
    femur = np.linalg.norm(pos[:, clip.index("ltibia")] - pos[:, clip.index("lfemur")], axis=-1)
    np.testing.assert_allclose(femur, femur[0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(clip.global_rotations), 1.0, atol=1e-9)


VOCAB = ["begin", "end", "nan", "1e400", "-", "x", "\n", ":hierarchy", "root", "a", "dof rx", "("]


@given(
    target=st.sampled_from(["asf", "amc"]),
    edits=st.lists(
        st.tuples(st.integers(0, len(ASF)), st.integers(0, 12), st.sampled_from(VOCAB)),
        min_size=1,
        max_size=4,
    ),
)
def test_corrupted_text_gives_a_result_or_a_value_error(
    target: str, edits: list[tuple[int, int, str]]
) -> None:
    text = ASF if target == "asf" else AMC
    for pos, cut, insert in edits:  # delete `cut` characters at pos, then insert a token
        pos = pos % (len(text) + 1)
        text = text[:pos] + insert + text[pos + cut :]
    asf, amc = (text, AMC) if target == "asf" else (ASF, text)
    try:
        skel = parse_asf(asf, "fuzz.asf")
        pos_out, rot_out, _ = amc_forward_kinematics(skel, parse_amc(amc, "fuzz.amc", skel))
    except ValueError as exc:
        assert str(exc).startswith(("fuzz.asf:", "fuzz.amc:")), str(exc)
    else:
        assert np.isfinite(pos_out).all() and np.isfinite(rot_out).all()


@pytest.mark.slow
@pytest.mark.shared_data
def test_every_real_cmu_02_clip_reads(shared_data: Path) -> None:
    files = sorted((shared_data / "mocap" / "cmu-02").glob("02_*.amc.gz"))
    assert len(files) == 10
    for path in files:
        clip = read_amc(path)
        assert clip.fps == 120.0 and clip.num_frames > 100, path
        y = clip.global_positions[..., 1]
        neck_top = y[:, clip.index("head")] - y.min(axis=1)
        assert 1.0 < np.median(neck_top) < 1.9, path  # jumps and crouches lower it briefly
        assert np.isfinite(clip.global_rotations).all()
