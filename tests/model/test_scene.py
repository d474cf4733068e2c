"""Scene loading (bundled habitat room), errors on bad files, and the crop box."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given
from hypothesis import strategies as st

from model.scene import Scene, crop_scene, estimate_floor, load_scene

ROOM = Path(__file__).resolve().parents[2] / "assets" / "habitat" / "simple_room.glb"
# The room's floor is the top of a slab at z = 0.145 m (the slab's underside is at -0.061).
ROOM_FLOOR = 0.1455


@pytest.fixture(scope="module")
def room() -> Scene:
    return load_scene(ROOM, up_axis="z", n_points=20_000, seed=1)


def test_room_floor_height_and_extent(room: Scene) -> None:
    assert room.points.shape == (20_000, 3)
    assert room.points.dtype == np.float32
    assert room.floor_height == pytest.approx(ROOM_FLOOR, abs=0.01)
    lo, hi = room.bounds
    # Z-up file: its 10.5 x 10.8 m footprint lies in world x, z; its 2.15 m height along +Y.
    assert hi[0] - lo[0] == pytest.approx(10.53, abs=0.05)
    assert hi[2] - lo[2] == pytest.approx(10.85, abs=0.05)
    assert hi[1] == pytest.approx(2.15, abs=0.02)
    # File +Y becomes world -Z: the tall box at file y in [-2.39, -0.39] is at world z > 0.
    tall = room.points[room.points[:, 1] > 2.0]
    assert tall[:, 2].min() > 0.3


def test_room_sampling_is_seeded(room: Scene) -> None:
    again = load_scene(ROOM, up_axis="z", n_points=20_000, seed=1)
    other = load_scene(ROOM, up_axis="z", n_points=20_000, seed=2)
    assert np.array_equal(room.points, again.points)
    assert not np.array_equal(room.points, other.points)


def test_room_signed_distance_and_nearest(room: Scene) -> None:
    # Inside the slab (positive), in the open air above the floor, in a table leg at (0, 0).
    q = np.array([[2.0, 0.05, 2.0], [-2.0, 1.0, -2.0], [0.0, 0.5, 0.0]])
    sd = room.signed_distance(q)
    assert sd is not None
    assert sd[0] == pytest.approx(ROOM_FLOOR - 0.05, abs=1e-3)
    assert sd[1] == pytest.approx(-(1.0 - ROOM_FLOOR), abs=1e-3)
    assert sd[2] > 0
    dist, _ = room.nearest(np.array([[-2.0, 1.0, -2.0]]), k=4)
    assert dist.shape == (1, 4)
    assert dist.min() == pytest.approx(1.0 - ROOM_FLOOR, abs=0.05)


def test_unit_scale_and_y_up(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(400.0, 10.0, 300.0))  # centimetres, Y up
    box.apply_translation((0.0, -5.0, 0.0))  # top at y = 0
    path = tmp_path / "box.obj"
    box.export(path)
    s = load_scene(path, unit_scale=0.01, n_points=5000)
    assert s.floor_height == pytest.approx(0.0, abs=0.01)
    assert s.bounds[1][0] == pytest.approx(2.0, abs=1e-3)


def test_point_cloud_npz_and_floor_override(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    floor = np.column_stack(
        [rng.uniform(-2, 2, 3000), np.full(3000, 0.3), rng.uniform(-2, 2, 3000)]
    )
    stray = np.array([[0.0, -0.5, 0.0]])  # one stray point below the floor
    path = tmp_path / "cloud.npz"
    np.savez(path, points=np.concatenate([floor, stray]))
    s = load_scene(path)
    assert s.mesh is None and s.signed_distance(np.zeros((1, 3))) is None
    assert s.floor_height == pytest.approx(0.3, abs=1e-6)
    assert load_scene(path, floor_height=0.1).floor_height == 0.1
    zup = load_scene(path, up_axis="z")  # file (x, y, z) → world (x, z, -y)
    assert np.allclose(zup.points[:-1, 2], -0.3)


def test_ply_point_cloud(tmp_path: Path) -> None:
    pts = np.random.default_rng(1).uniform(0, 1, (500, 3))
    path = tmp_path / "cloud.ply"
    trimesh.PointCloud(pts).export(path)
    s = load_scene(path)
    assert s.points.shape == (500, 3)
    assert s.floor_height == pytest.approx(np.percentile(pts[:, 1], 1.0))  # no layer: percentile


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("broken.glb", b"glTF\x02\x00\x00\x00garbage", "cannot read mesh"),
        ("broken.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 9\n", "cannot read mesh|empty|zero surface"),
        ("empty.obj", b"# nothing\n", "empty|no geometry|cannot read"),
        ("scene.fbx", b"anything", "unknown scene format '.fbx'; accepted"),
        ("bad.npz", b"not a zip", "cannot read npz"),
    ],
)
def test_bad_files_give_clear_errors(
    tmp_path: Path, name: str, content: bytes, message: str
) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as err:
        load_scene(path)
    assert name in str(err.value)


def test_npz_missing_key_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "wrong.npz"
    np.savez(path, verts=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="needs key 'points'"):
        load_scene(path)
    np.savez(path, points=np.zeros((0, 3)))
    with pytest.raises(ValueError, match="empty"):
        load_scene(path)
    with pytest.raises(FileNotFoundError, match=r"nope\.glb"):
        load_scene(tmp_path / "nope.glb")
    with pytest.raises(ValueError, match="up_axis"):
        load_scene(ROOM, up_axis="x")  # type: ignore[arg-type]


def test_estimate_floor_ignores_underside() -> None:
    rng = np.random.default_rng(3)
    top = np.column_stack([rng.uniform(0, 1, 900), np.full(900, 0.1), rng.uniform(0, 1, 900)])
    bottom = top - [0.0, 0.2, 0.0]
    pts = np.concatenate([top, bottom])
    normals = np.concatenate(
        [np.tile([0.0, 1.0, 0.0], (900, 1)), np.tile([0.0, -1.0, 0.0], (900, 1))]
    )
    assert estimate_floor(pts, normals) == pytest.approx(0.1)
    assert estimate_floor(pts) == pytest.approx(-0.1)  # without normals: lowest dense layer


@given(
    hx=st.floats(-4.0, 4.0),
    hz=st.floats(-4.0, 4.0),
    height=st.floats(0.9, 1.9),
    n=st.integers(200, 3000),
    seed=st.integers(0, 2**16),
)
def test_crop_has_fixed_count_and_contains_floor(
    room: Scene, hx: float, hz: float, height: float, n: int, seed: int
) -> None:
    head = np.array([hx, room.floor_height + height, hz])
    crop = crop_scene(room.points, head, n, np.random.default_rng(seed))
    assert crop.shape == (n, 3) and crop.dtype == np.float32
    # Window frame: the head's horizontal position subtracted, heights kept.
    assert np.abs(crop[:, [0, 2]]).max() <= 1.0 + 1e-5
    assert crop[:, 1].max() <= head[1] + 0.2 + 1e-5
    floor_pts = np.abs(crop[:, 1] - room.floor_height) < 0.01
    assert floor_pts.mean() >= 0.05  # the floor is inside the box and well represented


def test_crop_unites_boxes_along_a_trajectory(room: Scene) -> None:
    heads = np.column_stack([np.linspace(-3, 3, 120), np.full(120, 1.7), np.zeros(120)])
    crop = crop_scene(room.points, heads, 4000, np.random.default_rng(0))
    assert crop[:, 0].min() < -0.9 and crop[:, 0].max() > 5.9  # origin = first head (x = -3)


def test_crop_far_from_scene_uses_nearest_points(room: Scene) -> None:
    crop = crop_scene(room.points, np.array([50.0, 1.7, 50.0]), 64)
    assert crop.shape == (64, 3)
    nearest = np.sort(np.linalg.norm(room.points - [50.0, 1.7, 50.0], axis=1))[:64]
    got = np.linalg.norm(crop - np.array([0.0, 1.7, 0.0]), axis=1)  # crop origin = (50, 0, 50)
    assert np.allclose(np.sort(got), nearest, atol=1e-4)


def test_signed_distance_on_a_large_mesh() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)  # 20480 faces
    s = Scene(points=np.asarray(sphere.vertices), floor_height=-1.0, mesh=sphere)
    sd = s.signed_distance(np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 2.0, 0.0]]))
    assert sd is not None
    assert sd[0] == pytest.approx(1.0, abs=0.01) and sd[1] == pytest.approx(0.5, abs=0.01)
    assert sd[2] == pytest.approx(-1.0, abs=0.01)


def test_shared_habitat_stage_is_y_up(shared_data: Path) -> None:
    stage = load_scene(shared_data / "scenes/habitat-test-assets/stage_floor1.glb", n_points=20_000)
    lo, hi = stage.bounds
    assert hi[0] - lo[0] == pytest.approx(20.0, abs=0.1)
    assert hi[2] - lo[2] == pytest.approx(20.0, abs=0.1)
    assert hi[1] - lo[1] < 2.0  # a terrain, not a wall: Y is already up
    assert abs(stage.floor_height) < 0.05
