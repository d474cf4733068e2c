"""Transform presets (identity, unity, zup) and the tracking→scene rigid transform."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.transforms import RigidTransform, SourceTransform, preset_matrix
from model.rotations_np import matrix_to_quat, quat_to_matrix

unit_quats = (
    st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4)
    .filter(lambda q: sum(v * v for v in q) > 1e-3)
    .map(lambda q: np.asarray(q) / np.linalg.norm(q))
)
vectors = st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 3).map(np.asarray)


def yaw_quat(axis: int, angle: float) -> np.ndarray:
    q = np.zeros(4)
    q[axis] = math.sin(angle / 2)
    q[3] = math.cos(angle / 2)
    return q


def same_rotation(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(abs(abs(float(np.dot(a, b))) - 1.0) < 1e-9)


def test_identity_is_a_no_op() -> None:
    q = yaw_quat(1, 0.7)
    pos, ori = SourceTransform().apply(np.array([1.0, 2.0, 3.0]), q)
    np.testing.assert_allclose(pos, [1, 2, 3])
    assert same_rotation(ori, q)


def test_unity_negates_z_and_mirrors_the_quaternion() -> None:
    t = SourceTransform("unity")
    q = np.array([0.1, 0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    pos, ori = t.apply(np.array([1.0, 2.0, 3.0]), q)
    np.testing.assert_allclose(pos, [1, 2, -3])
    assert same_rotation(ori, np.array([-q[0], -q[1], q[2], q[3]]))


def test_zup_maps_up_to_y_and_yaw_about_z_to_yaw_about_y() -> None:
    t = SourceTransform("zup")
    pos, _ = t.apply(np.array([0.0, 0.0, 1.7]), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(pos, [0, 1.7, 0], atol=1e-12)
    fwd, _ = t.apply(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(fwd, [0, 0, -1], atol=1e-12)
    _, ori = t.apply(np.zeros(3), yaw_quat(2, 0.5))
    assert same_rotation(ori, yaw_quat(1, 0.5))


@pytest.mark.parametrize("preset", ["identity", "unity", "zup"])
@given(q=unit_quats, local=vectors, origin=vectors)
def test_points_on_the_tracker_move_consistently(
    preset: str, q: np.ndarray, local: np.ndarray, origin: np.ndarray
) -> None:
    """A point at `local` in the tracker's frame lands at the same world point either way."""
    scene = RigidTransform((0.0, math.sin(0.3), 0.0, math.cos(0.3)), (0.5, -1.0, 2.0))
    t = SourceTransform(preset, scene)
    pos, ori = t.apply(origin, q)
    basis = preset_matrix(preset)
    # The tracker-frame point in source space, then through the same transform:
    point_src = quat_to_matrix(q) @ local + origin
    point_world, _ = t.apply(point_src, np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(quat_to_matrix(ori) @ (basis @ local) + pos, point_world, atol=1e-9)
    assert abs(np.linalg.norm(ori) - 1) < 1e-12 and ori[3] >= 0
    assert np.linalg.det(quat_to_matrix(ori)) == pytest.approx(1.0)


@given(unit_quats)
def test_matrix_quat_roundtrip(q: np.ndarray) -> None:
    assert same_rotation(matrix_to_quat(quat_to_matrix(q)), q)


def test_rigid_transform_rotates_then_translates() -> None:
    quarter_about_y = RigidTransform((0.0, math.sqrt(0.5), 0.0, math.sqrt(0.5)), (1.0, 0.0, 0.0))
    pos, ori = SourceTransform(scene=quarter_about_y).apply(
        np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])
    )
    np.testing.assert_allclose(pos, [1, 0, -1], atol=1e-12)
    assert same_rotation(ori, np.array(quarter_about_y.rotation))


def test_rigid_transform_dict_roundtrip_and_errors() -> None:
    rt = RigidTransform.from_dict({"rotation": [0, 0, 0, 1], "translation": [0, -0.9, 0]})
    assert RigidTransform.from_dict(rt.to_dict()) == rt
    with pytest.raises(ValueError, match="unknown rigid transform keys"):
        RigidTransform.from_dict({"rot": [0, 0, 0, 1]})
    with pytest.raises(ValueError, match="unit quaternion"):
        RigidTransform((0.0, 0.0, 0.0, 2.0))
    with pytest.raises(ValueError, match="finite"):
        RigidTransform(translation=(math.nan, 0.0, 0.0))


def test_unknown_preset_lists_the_accepted_ones() -> None:
    with pytest.raises(ValueError, match="accepted: identity, unity, zup"):
        SourceTransform("yup")
