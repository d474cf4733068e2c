"""`read_mocap` dispatch, `find_mocap_files` discovery and `inspect_summary`."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from model.data.readers import SUFFIXES, find_mocap_files, inspect_summary, read_mocap

BVH = """HIERARCHY
ROOT hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT head
  {
    OFFSET 0 80 0
    CHANNELS 3 Zrotation Xrotation Yrotation
  }
  JOINT foot
  {
    OFFSET 0 -88 0
    CHANNELS 3 Zrotation Xrotation Yrotation
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 90 0 0 0 0 0 0 0 0 0 0
1 90 0 0 0 0 0 0 0 0 0 0
2 90 0 0 0 0 0 0 0 0 0 0
"""

ASF = """:units
  length 0.0254
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name spine
     direction 0 1 0
     length 0.5
     axis 0 0 0 XYZ
     dof rx ry rz
  end
:hierarchy
  begin
    root spine
  end
"""
AMC = ":DEGREES\n1\nroot 0 1 0 0 0 0\nspine 0 0 0\n2\nroot 0 1 0 0 0 0\nspine 0 0 10\n"


@pytest.fixture
def corpus(tmp_path: Path) -> Path:
    """A folder tree with one file of each readable kind and some that are not mocap."""
    (tmp_path / "b" / "deep").mkdir(parents=True)
    (tmp_path / "walk.bvh").write_text(BVH)
    (tmp_path / "b" / "deep" / "Run.BVH.GZ").write_bytes(gzip.compress(BVH.encode()))
    (tmp_path / "b" / "11.asf").write_text(ASF)
    (tmp_path / "b" / "11_01.amc").write_text(AMC)
    (tmp_path / "b" / "11_02.amc.gz").write_bytes(gzip.compress(AMC.encode()))
    poses, trans = np.zeros((2, 156)), np.zeros((2, 3))
    np.savez(tmp_path / "seq.npz", poses=poses, trans=trans, mocap_framerate=np.array(60.0))
    (tmp_path / "notes.txt").write_text("not mocap")
    (tmp_path / "b" / "labels.json").write_text("{}")
    return tmp_path


def test_find_mocap_files_recurses_sorts_and_dedupes(corpus: Path) -> None:
    found = find_mocap_files([corpus, corpus / "walk.bvh"])
    rel = [p.relative_to(corpus).as_posix() for p in found]
    assert rel == ["b/11_01.amc", "b/11_02.amc.gz", "b/deep/Run.BVH.GZ", "seq.npz", "walk.bvh"]
    assert found == sorted(found)


def test_find_mocap_files_rejects_unknown_and_missing(corpus: Path) -> None:
    with pytest.raises(ValueError, match=r"notes\.txt: unknown mocap file type; accepted: \.bvh"):
        find_mocap_files([corpus / "notes.txt"])
    with pytest.raises(ValueError, match="no such file or folder"):
        find_mocap_files([corpus / "absent"])


def test_read_mocap_dispatches_every_format(corpus: Path) -> None:
    clips = [read_mocap(p) for p in find_mocap_files([corpus])]
    formats = [c.source_format for c in clips]
    assert formats == ["asf_amc", "asf_amc", "bvh", "amass", "bvh"]
    fps = [c.fps for c in clips]
    assert fps == [120.0, 120.0, 30.0, 60.0, 30.0]
    for clip in clips:
        assert clip.global_positions.shape == (clip.num_frames, len(clip.parents), 3)
        assert clip.global_rotations.shape == (clip.num_frames, len(clip.parents), 3, 3)
    bvh = clips[-1]
    assert bvh.units_guess == "cm"
    np.testing.assert_allclose(bvh.global_positions[2, 0], [0.02, 0.9, 0.0])
    np.testing.assert_allclose(clips[2].global_positions, bvh.global_positions)  # .gz == plain
    amc = clips[1]
    np.testing.assert_allclose(amc.global_positions[0, 0], [0, 1, 0])  # metres (length 0.0254)


def test_read_mocap_options(corpus: Path) -> None:
    as_m = read_mocap(corpus / "walk.bvh", units="m")
    assert as_m.units_guess == "m"
    np.testing.assert_allclose(as_m.global_positions[2, 0], [2, 90, 0])
    moved = corpus / "motion.amc"
    moved.write_text(AMC)
    clip = read_mocap(moved, asf=corpus / "b" / "11.asf", fps=30.0)
    assert clip.fps == 30.0 and clip.meta["asf"].endswith("11.asf")
    with pytest.raises(ValueError, match=r"clip\.fbx: unknown mocap file type; accepted: "):
        read_mocap(corpus / "clip.fbx")
    with pytest.raises(ValueError, match=r"apply to \.amc files only"):
        read_mocap(corpus / "walk.bvh", fps=60.0)
    with pytest.raises(ValueError, match="AMASS files are in metres"):
        read_mocap(corpus / "seq.npz", units="cm")
    assert SUFFIXES == (".bvh", ".bvh.gz", ".amc", ".amc.gz", ".npz")


def test_inspect_summary_is_json_ready(corpus: Path) -> None:
    summary = inspect_summary(read_mocap(corpus / "walk.bvh"))
    json.dumps(summary)  # must serialise as is
    assert summary["frames"] == 3 and summary["fps"] == 30.0
    assert summary["duration_s"] == pytest.approx(0.1)
    assert summary["units_guess"] == "cm" and summary["format"] == "bvh"
    assert summary["joints"] == [
        {"name": "hips", "parent": None, "parent_index": -1},
        {"name": "head", "parent": "hips", "parent_index": 0},
        {"name": "foot", "parent": "hips", "parent_index": 0},
    ]
    assert summary["first_frame_height_m"] == pytest.approx(1.68)
    assert summary["meta"]["file"].endswith("walk.bvh")
