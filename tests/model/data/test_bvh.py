"""BVH reader: hand-computed FK, channel orders, position channels, gzip, units, bad input."""

from __future__ import annotations

import gzip
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from model.data.bvh import bvh_from_text, read_bvh, skeleton_span

# Root with 6 channels, a child rotating in "Xrotation Zrotation" order, a leaf with an End Site.
CHAIN = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
  JOINT child
  {
    OFFSET 0 1 0
    CHANNELS 2 {child_channels}
    JOINT leaf
    {
      OFFSET 1 0 0
      End Site
      {
        OFFSET 0 0.5 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
0 0 0 0 0 0 0 0
1 2 3 90 0 0 {child_values}
"""


def write(tmp_path: Path, text: str, name: str = "clip.bvh") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def chain(tmp_path: Path, channels: str, values: str) -> Path:
    text = CHAIN.replace("{child_channels}", channels).replace("{child_values}", values)
    return write(tmp_path, text)


def test_hand_computed_chain(tmp_path: Path) -> None:
    clip = read_bvh(chain(tmp_path, "Xrotation Zrotation", "90 90"), units="m")
    assert clip.joint_names == ["root", "child", "leaf"]  # the End Site is not a joint
    assert clip.parents == [-1, 0, 1]
    assert clip.fps == 30.0
    assert clip.meta["end_sites"] == "1"
    # Frame 0: the rest pose, straight from the offsets.
    np.testing.assert_allclose(clip.global_positions[0], [[0, 0, 0], [0, 1, 0], [1, 1, 0]])
    np.testing.assert_allclose(clip.global_rotations[0], np.broadcast_to(np.eye(3), (3, 3, 3)))
    # Frame 1 by hand. Root at (1,2,3), Ry(90): x→-z, z→x. Child offset (0,1,0) is unchanged by
    # Ry → child at (1,3,3). Child local = Rx(90) @ Rz(90): leaf offset (1,0,0) → Rz → (0,1,0)
    # → Rx → (0,0,1) → root Ry → (1,0,0) → leaf at (2,3,3).
    np.testing.assert_allclose(
        clip.global_positions[1], [[1, 2, 3], [1, 3, 3], [2, 3, 3]], atol=1e-12
    )
    ry = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(clip.global_rotations[1, 0], ry, atol=1e-12)
    np.testing.assert_allclose(clip.global_rotations[1, 1], ry @ rx @ rz, atol=1e-12)
    np.testing.assert_allclose(clip.global_rotations[1, 2], ry @ rx @ rz, atol=1e-12)


def test_channel_order_is_the_listed_order(tmp_path: Path) -> None:
    # Same values, swapped order: local = Rz(90) @ Rx(90). Leaf offset (1,0,0) → Rx → (1,0,0)
    # → Rz → (0,1,0) → root Ry → (0,1,0) → leaf at child + (0,1,0) = (1,4,3).
    clip = read_bvh(chain(tmp_path, "Zrotation Xrotation", "90 90"), units="m")
    np.testing.assert_allclose(clip.global_positions[1, 2], [1, 4, 3], atol=1e-12)


@given(
    order=st.permutations("XYZ"),
    angles=st.lists(st.floats(-180, 180), min_size=3, max_size=3),
)
def test_any_rotation_order_matches_intrinsic_euler(order: list[str], angles: list[float]) -> None:
    channels = " ".join(f"{axis}rotation" for axis in order)
    text = (
        f"HIERARCHY\nROOT r\n{{\nOFFSET 0 0 0\nCHANNELS 3 {channels}\n"
        "End Site\n{\nOFFSET 0 1 0\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.01\n"
        + " ".join(repr(a) for a in angles)
        + "\n"
    )
    with tempfile.TemporaryDirectory() as tmp:
        clip = read_bvh(write(Path(tmp), text), units="m")
    # scipy: upper-case axes = intrinsic rotations, R = R_first @ R_second @ R_third.
    expected = Rotation.from_euler("".join(order), angles, degrees=True).as_matrix()
    np.testing.assert_allclose(clip.global_rotations[0, 0], expected, atol=1e-9)
    assert clip.fps == 100.0


POSITION_CHILD = """HIERARCHY
ROOT root
{
  OFFSET 5 0 0
  CHANNELS 1 Zrotation
  JOINT mid
  {
    OFFSET 1 0 0
    CHANNELS 4 Zrotation Xposition Yposition Zposition
    JOINT tip
    {
      OFFSET 0 2 0
      CHANNELS 1 Yposition
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.5
90 90 3 0 1 7
"""


def test_position_channels_on_non_root_joints(tmp_path: Path) -> None:
    clip = read_bvh(write(tmp_path, POSITION_CHILD), units="m")
    # Root: OFFSET (5,0,0) is its position (no position channels), Rz(90).
    # mid: Zrotation 90, local translation (3,0,1) from its channels replacing OFFSET (1,0,0);
    #      root Rz(90)(3,0,1) = (0,3,1) → mid at (5,3,1); mid's own Rz(90) → Rz(180) total.
    # tip: Yposition 7 replaces only Y of OFFSET (0,2,0) → (0,7,0); Rz(180)(0,7,0) = (0,-7,0).
    np.testing.assert_allclose(
        clip.global_positions[0], [[5, 0, 0], [5, 3, 1], [5, -4, 1]], atol=1e-12
    )
    assert clip.fps == 2.0


def test_gzip_equals_plain(tmp_path: Path) -> None:
    text = CHAIN.replace("{child_channels}", "Xrotation Zrotation").replace(
        "{child_values}", "10 20"
    )
    plain = read_bvh(write(tmp_path, text))
    gz_path = tmp_path / "clip.bvh.gz"
    with gzip.open(gz_path, "wt") as fh:
        fh.write(text.replace("\n", "\r\n"))  # CRLF inside gzip as well
    packed = read_bvh(gz_path)
    assert packed.name == plain.name == "clip"
    np.testing.assert_array_equal(packed.global_positions, plain.global_positions)
    np.testing.assert_array_equal(packed.global_rotations, plain.global_rotations)


def _scaled_skeleton(scale: float) -> str:
    """A 1.7-unit-tall standing figure (hips, spine, head, legs) at the given scale."""
    o = lambda x, y, z: f"OFFSET {x * scale:g} {y * scale:g} {z * scale:g}"  # noqa: E731
    return f"""HIERARCHY
ROOT hips
{{
  {o(0, 0.9, 0)}
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT head
  {{
    {o(0, 0.8, 0)}
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {{
      {o(0, 0.1, 0)}
    }}
  }}
  JOINT leg
  {{
    {o(0.1, -0.85, 0)}
    CHANNELS 3 Zrotation Xrotation Yrotation
  }}
}}
MOTION
Frames: 1
Frame Time: 0.0333333
{0.2 * scale:g} {0.9 * scale:g} 0 0 0 0 0 0 0 0 30 0
"""


def test_units_cm_and_m_agree_and_override(tmp_path: Path) -> None:
    in_m = read_bvh(write(tmp_path, _scaled_skeleton(1.0), "m.bvh"))
    in_cm = read_bvh(write(tmp_path, _scaled_skeleton(100.0), "cm.bvh"))
    assert in_m.units_guess == "m"
    assert in_cm.units_guess == "cm"
    assert "guessed cm" in in_cm.meta["units_reason"]
    np.testing.assert_allclose(in_cm.global_positions, in_m.global_positions, atol=1e-12)
    np.testing.assert_allclose(in_cm.offsets, in_m.offsets, atol=1e-12)
    forced = read_bvh(tmp_path / "cm.bvh", units="m")
    assert forced.units_guess == "m"
    np.testing.assert_allclose(forced.global_positions, 100 * in_m.global_positions, atol=1e-9)
    with pytest.raises(ValueError, match="unknown units 'feet'"):
        read_bvh(tmp_path / "cm.bvh", units="feet")


GOOD = CHAIN.replace("{child_channels}", "Xrotation Zrotation").replace("{child_values}", "1 2")
GOOD_LINES = GOOD.splitlines()
MOTION_LINE = GOOD_LINES.index("MOTION") + 1  # 1-based line number of MOTION


def _edit(line_no: int, new: str) -> str:
    lines = list(GOOD_LINES)
    lines[line_no - 1] = new
    return "\n".join(lines) + "\n"


BAD_BVH = [
    ("truncated motion", "\n".join(GOOD_LINES[:-1]) + "\n", MOTION_LINE + 3, "Frames: 2"),
    ("wrong value count", _edit(MOTION_LINE + 4, "1 2 3 90 0 0 1"), MOTION_LINE + 4, "7 values"),
    ("nan value", _edit(MOTION_LINE + 4, "1 2 3 nan 0 0 1 2"), MOTION_LINE + 4, "non-finite"),
    ("inf value", _edit(MOTION_LINE + 3, "1 2 3 0 inf 0 1 2"), MOTION_LINE + 3, "non-finite"),
    ("text in motion", _edit(MOTION_LINE + 3, "1 2 3 0 x 0 1 2"), MOTION_LINE + 3, "'x'"),
    ("bad frames count", _edit(MOTION_LINE + 1, "Frames: two"), MOTION_LINE + 1, "Frames"),
    ("zero frames", _edit(MOTION_LINE + 1, "Frames: 0"), MOTION_LINE + 1, ">= 1"),
    ("too many frames", _edit(MOTION_LINE + 1, "Frames: 5"), MOTION_LINE + 4, "Frames: 5"),
    ("bad frame time", _edit(MOTION_LINE + 2, "Frame Time: 0"), MOTION_LINE + 2, "Frame Time"),
    ("missing frame time", _edit(MOTION_LINE + 2, "0.03"), MOTION_LINE + 2, "Frame Time"),
    ("no motion", "\n".join(GOOD_LINES[:10]) + "\n", 10, "no MOTION"),
    ("unknown channel", _edit(9, "    CHANNELS 2 Xrotation Wrotation"), 9, "Wrotation"),
    ("repeated channel", _edit(9, "    CHANNELS 2 Xrotation Xrotation"), 9, "twice"),
    ("channel count", _edit(9, "    CHANNELS 9 Xrotation Zrotation"), 9, "0-6"),
    ("bad offset", _edit(8, "    OFFSET 0 one 0"), 8, "number"),
    ("nan offset", _edit(8, "    OFFSET 0 nan 0"), 8, "non-finite"),
    ("duplicate joint", _edit(10, "    JOINT child"), 10, "duplicate"),
    ("junk keyword", _edit(10, "    BONE leaf"), 10, "BONE"),
    ("missing brace", _edit(len(GOOD_LINES[: MOTION_LINE - 1]), ""), MOTION_LINE - 2, "ends"),
    ("second root", _edit(MOTION_LINE - 1, "}\nROOT other"), MOTION_LINE, "second ROOT"),
]


@pytest.mark.parametrize(("case", "text", "line", "needle"), BAD_BVH, ids=[c[0] for c in BAD_BVH])
def test_malformed_bvh_names_file_and_line(
    tmp_path: Path, case: str, text: str, line: int, needle: str
) -> None:
    path = write(tmp_path, text, "bad.bvh")
    with pytest.raises(ValueError) as info:
        read_bvh(path, units="m")
    message = str(info.value)
    assert message.startswith(f"{path}:{line}: "), message
    assert needle in message, message


def test_not_gzip_and_cut_gzip(tmp_path: Path) -> None:
    fake = write(tmp_path, GOOD, "fake.bvh.gz")
    with pytest.raises(ValueError, match=r"fake\.bvh\.gz: cannot read"):
        read_bvh(fake)
    cut = tmp_path / "cut.bvh.gz"
    cut.write_bytes(gzip.compress(GOOD.encode())[:-12])
    with pytest.raises(ValueError, match=r"cut\.bvh\.gz: cannot read"):
        read_bvh(cut)
    with pytest.raises(FileNotFoundError, match=r"absent\.bvh"):
        read_bvh(tmp_path / "absent.bvh")


@pytest.mark.shared_data
def test_real_bandai_clips(shared_data: Path) -> None:
    mocap = shared_data / "mocap"
    files = sorted((mocap / "bandai-namco-1" / "bvh").glob("*.bvh.gz"))
    more = sorted((mocap / "bandai-namco-2" / "bvh").glob("*.bvh.gz"))
    assert files and more
    for path in [*files[:: len(files) // 3][:3], more[len(more) // 2]]:
        clip = read_bvh(path)
        assert len(clip.joint_names) == 22 and clip.fps == 30.0
        assert clip.units_guess == "cm" and clip.meta["length_scale"] == "0.01"
        y = clip.global_positions[0, :, 1]
        head, hips = y[clip.index("Head")], y[clip.index("Hips")]
        feet = max(y[clip.index("Foot_L")], y[clip.index("Foot_R")])
        assert head > hips > feet, path
        assert 1.2 < head - min(y) < 2.1, path  # metres, head joint above the lowest toe
        np.testing.assert_allclose(
            np.linalg.det(clip.global_rotations[::10].reshape(-1, 3, 3)), 1.0, atol=1e-9
        )


def test_span_skips_a_placement_root() -> None:
    # Root → hips (4 m of world translation) → two 1 m legs: the span is the legs, 2 m.
    positions = np.array([[0, 0, 0], [4, 1, 0], [4, 0, 0], [4, 2, 0]], dtype=float)
    assert skeleton_span(positions, [-1, 0, 1, 1]) == pytest.approx(2.0)
    # With a second child the root is a real joint and its links count.
    assert skeleton_span(positions, [-1, 0, 1, 0]) == pytest.approx(
        1 + np.hypot(4, 1) + np.hypot(4, 2)
    )


VOCAB = ["{", "}", "nan", "1e400", "-", "x", "\n", "JOINT j", "End Site", "CHANNELS 3", "ROOT", "0"]


@given(
    edits=st.lists(
        st.tuples(st.integers(0, len(GOOD)), st.integers(0, 12), st.sampled_from(VOCAB)),
        min_size=1,
        max_size=4,
    )
)
def test_corrupted_text_gives_a_clip_or_a_value_error(edits: list[tuple[int, int, str]]) -> None:
    text = GOOD
    for pos, cut, insert in edits:  # delete `cut` characters at pos, then insert a token
        text = text[:pos] + insert + text[pos + cut :]
    try:
        clip = bvh_from_text(text, "fuzz.bvh", units="m")
    except ValueError as exc:
        assert str(exc).startswith("fuzz.bvh:"), str(exc)
    else:
        assert np.isfinite(clip.global_positions).all()
        assert all(p < i for i, p in enumerate(clip.parents))
