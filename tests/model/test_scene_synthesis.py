"""Scene synthesis: floor at the contact height, furniture clear of the body, world transform."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from model.scene_synthesis import (
    EVAL_SYNTHESIS,
    Box,
    SynthesisConfig,
    contact_height,
    synthesize_scene,
    with_offset,
)
from model.skeleton import load_body


def walking_joints(t: int = 90, lift: float = 0.07, dx: float = 3.0) -> np.ndarray:
    """The rest body sliding along +X with its lowest joint `lift` above y = 0, feet bobbing."""
    rest = load_body().rest_joints
    j = np.broadcast_to(rest, (t, 22, 3)).copy()
    j[..., 1] += lift - rest[:, 1].min()
    j[..., 0] += np.linspace(0.0, dx, t)[:, None]
    j[:, [10, 11], 1] = lift  # both feet flat at the lowest height
    j[:, [7, 10], 1] += 0.1 * np.abs(np.sin(np.linspace(0, 6 * np.pi, t)))[:, None]
    return j


def test_contact_height_is_the_resting_foot() -> None:
    j = walking_joints(lift=0.07)
    assert contact_height(j) == pytest.approx(0.07, abs=1e-6)
    j[3, 10, 1] = -1.0  # one glitched frame does not sink the floor
    assert contact_height(j) == pytest.approx(0.07, abs=1e-6)


@settings(max_examples=12)
@given(seed=st.integers(0, 2**20))
def test_furniture_and_walls_clear_of_swept_volume(seed: int) -> None:
    j = walking_joints(t=45)
    cfg = SynthesisConfig(furniture=(3, 6), wall_prob=1.0)
    out = synthesize_scene(j, np.random.default_rng(seed), cfg)
    moved = out.transform.points(j)
    for box in out.boxes:
        assert box.clear_of(j, cfg.clearance)
        # Independent check in the transformed world against the closed mesh: no joint inside.
    sd = out.scene.signed_distance(moved.reshape(-1, 3))
    assert sd is not None
    assert sd.max() <= 1e-6  # feet may touch the floor (distance 0), never inside geometry


def test_floor_moves_with_the_world_offset() -> None:
    j = walking_joints(lift=0.07)
    cfg = SynthesisConfig(world_offset=0.4, random_yaw=True)
    for seed in range(5):
        out = synthesize_scene(j, np.random.default_rng(seed), cfg)
        tf = out.transform
        assert abs(tf.offset_y) <= 0.4
        assert out.scene.floor_height == pytest.approx(0.07 + tf.offset_y, abs=1e-6)
        # The floor's points are at the moved floor height; the moved feet still rest on it.
        ys = out.scene.points[:, 1]
        assert np.isclose(ys, out.scene.floor_height, atol=1e-5).mean() > 0.2
        assert contact_height(tf.points(j)) == pytest.approx(out.scene.floor_height, abs=1e-6)
    offsets = {
        round(synthesize_scene(j, np.random.default_rng(s), cfg).transform.offset_y, 6)
        for s in range(5)
    }
    assert len(offsets) == 5


def test_yaw_rotates_scene_and_motion_together() -> None:
    j = walking_joints()
    out = synthesize_scene(j, np.random.default_rng(7), SynthesisConfig(world_offset=0.0))
    tf = out.transform
    assert tf.yaw != 0.0
    rot = tf.rotations(np.eye(3))
    assert np.allclose(rot @ rot.T, np.eye(3))
    # Relative geometry is preserved: distance from the pelvis path start to each box center.
    moved_pelvis = tf.points(j[0, 0])
    for box in out.boxes:
        d0 = np.linalg.norm(box.center - j[0, 0])
        d1 = np.linalg.norm(tf.points(box.center) - moved_pelvis)
        assert d0 == pytest.approx(d1, abs=1e-9)


def test_seeded_and_eval_settings() -> None:
    j = walking_joints()
    a = synthesize_scene(j, np.random.default_rng(3))
    b = synthesize_scene(j, np.random.default_rng(3))
    assert np.array_equal(a.scene.points, b.scene.points)
    ev = synthesize_scene(j, np.random.default_rng(3), EVAL_SYNTHESIS)
    assert ev.transform.yaw == 0.0 and ev.transform.offset_y == 0.0
    assert ev.scene.floor_height == pytest.approx(contact_height(j))
    up = with_offset(ev, 0.3)
    assert up.scene.floor_height == pytest.approx(ev.scene.floor_height + 0.3)
    assert np.allclose(up.scene.points[:, 1], ev.scene.points[:, 1] + 0.3, atol=1e-6)
    assert up.transform.offset_y == pytest.approx(0.3)


def test_box_mesh_matches_its_inside_test() -> None:
    box = Box(center=np.array([1.0, 0.5, -2.0]), half=np.array([0.4, 0.5, 0.2]), yaw=0.7)
    mesh = box.mesh()
    rng = np.random.default_rng(0)
    q = box.center + rng.uniform(-1.3, 1.3, (500, 3)) * box.half.max()
    inside = (np.abs(box.to_local(q)) <= box.half).all(axis=1)
    assert 0 < inside.sum() < len(q)
    assert np.array_equal(_winding_inside(mesh, q), inside)


def _winding_inside(mesh: object, q: np.ndarray) -> np.ndarray:
    from model.scene import Scene

    sd = Scene(points=np.zeros((1, 3)), floor_height=0.0, mesh=mesh).signed_distance(q)  # type: ignore[arg-type]
    assert sd is not None
    return sd > 0


def test_bad_joints_shape() -> None:
    with pytest.raises(ValueError, match=r"joints must be \(T, 22, 3\)"):
        synthesize_scene(np.zeros((10, 21, 3)), np.random.default_rng(0))


def test_box_points_lie_on_visible_faces() -> None:
    from model.scene_synthesis import _box_points

    box = Box(center=np.array([0.5, 0.4, 0.0]), half=np.array([0.3, 0.4, 0.6]), yaw=1.1)
    pts = _box_points(box, np.random.default_rng(0), density=2000.0)
    local = np.abs(box.to_local(pts))
    on_face = np.isclose(local, box.half, atol=1e-9).any(axis=1)
    assert on_face.all() and (local <= box.half + 1e-9).all()
    assert (box.to_local(pts)[:, 1] > -box.half[1] + 1e-9).all()  # no bottom-face samples
    top = np.isclose(box.to_local(pts)[:, 1], box.half[1])
    assert top.mean() == pytest.approx(0.36 / 1.8, abs=0.03)  # top area share of the 5 faces
