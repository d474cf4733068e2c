"""Property tests of the rotation maths: the torch module (model/rotations.py) and its numpy twin
(model/rotations_np.py) pass the same checks, agree with each other, and torch's gradients hold."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model import rotations as R
from model import rotations_np as Rn

TOL = 1e-6

_unit = st.floats(-1.0, 1.0, allow_nan=False)
_scale = st.floats(1e-3, 1e3)

NAMES = (
    "normalize", "quat_normalize", "quat_conj", "quat_mul", "quat_rotate", "quat_to_matrix",
    "matrix_to_quat", "quat_to_axis_angle", "axis_angle_to_quat", "quat_slerp",
    "axis_angle_to_matrix", "matrix_to_axis_angle", "rot6d_to_matrix", "matrix_to_rot6d",
    "quat_to_rot6d", "rot6d_to_quat", "orthonormalize", "geodesic_angle", "rotation_between",
    "yaw_matrix",
)  # fmt: skip
NUMPY_ONLY = {
    "euler_to_matrix", "matrix_to_euler_zxy", "matrix_to_euler_yxz", "rodrigues", "swing",
    "quat_mul_floats",
}  # fmt: skip


class TorchAsNumpy:
    """`model.rotations` behind numpy arrays in and out, so one test body checks both twins."""

    def __getattr__(self, name: str) -> Callable[..., np.ndarray]:
        fn = getattr(R, name)

        def call(*args: Any) -> np.ndarray:
            targs = [
                a if isinstance(a, float) else torch.from_numpy(np.array(a, float)) for a in args
            ]
            with torch.no_grad():
                return np.asarray(fn(*targs).numpy())

        return call


# Each test taking `rot` runs once per implementation.
both = pytest.mark.parametrize("rot", [Rn, TorchAsNumpy()], ids=["numpy", "torch"])


@st.composite
def quats(draw: st.DrawFn) -> np.ndarray:
    """Random quaternions, deliberately not normalised (norm between 1e-3 and 1e3)."""
    q = np.array([draw(_unit) for _ in range(4)])
    if np.linalg.norm(q) < 1e-2:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return q / np.linalg.norm(q) * draw(_scale)


@st.composite
def axes(draw: st.DrawFn) -> np.ndarray:
    v = np.array([draw(_unit) for _ in range(3)])
    return v / np.linalg.norm(v) if np.linalg.norm(v) > 1e-2 else np.array([0.0, 1.0, 0.0])


def _unit_rows(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _edge_rotations() -> np.ndarray:
    """Axis-angle edge cases: identity, 180° about each axis and random axes, tiny angles."""
    rand_axes = _unit_rows(np.random.default_rng(7).normal(size=(4, 3)))
    cases = [
        np.zeros((1, 3)),
        math.pi * np.eye(3),
        math.pi * rand_axes,
        (math.pi - 1e-7) * rand_axes,
        1e-9 * rand_axes,
        1e-5 * np.eye(3),
        np.array([[0.0, 0.0, 1e-300]]),
    ]
    return np.concatenate(cases)


def _close(a: np.ndarray, b: np.ndarray, atol: float = TOL) -> None:
    np.testing.assert_allclose(a, b, atol=atol, rtol=0)


def _same_rotation_quat(a: np.ndarray, b: np.ndarray) -> None:
    """q and -q are the same rotation: compare up to sign."""
    dot = np.abs((_unit_rows(a) * _unit_rows(b)).sum(-1))
    _close(dot, np.ones_like(dot))


def _assert_rotation_matrix(m: np.ndarray) -> None:
    assert m.dtype == np.float64
    _close(np.swapaxes(m, -1, -2) @ m, np.broadcast_to(np.eye(3), m.shape))
    _close(np.linalg.det(m), np.ones(m.shape[:-2]))


# --- round trips ---------------------------------------------------------------------------------


@both
@given(q=quats())
def test_quat_matrix_round_trip(rot: Any, q: np.ndarray) -> None:
    m = rot.quat_to_matrix(q)
    _assert_rotation_matrix(m)
    back = rot.matrix_to_quat(m)
    _same_rotation_quat(back, q)
    assert back[3] >= 0  # the representative with w >= 0
    _close(rot.quat_to_matrix(back), m)


@both
def test_edge_cases_round_trip_through_every_form(rot: Any) -> None:
    aa = _edge_rotations()
    m = rot.axis_angle_to_matrix(aa)
    _assert_rotation_matrix(m)
    for back in (
        rot.quat_to_matrix(rot.matrix_to_quat(m)),
        rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(m)),
        rot.rot6d_to_matrix(rot.matrix_to_rot6d(m)),
        rot.quat_to_matrix(rot.rot6d_to_quat(rot.quat_to_rot6d(rot.matrix_to_quat(m)))),
    ):
        _close(back, m)
    # Angles survive (π stays π; tiny angles stay tiny, not 0 or NaN).
    angle = np.linalg.norm(rot.matrix_to_axis_angle(m), axis=-1)
    _close(angle, np.linalg.norm(aa, axis=-1))


@both
def test_180_degrees_about_each_axis_is_exact(rot: Any) -> None:
    m = rot.axis_angle_to_matrix(math.pi * np.eye(3))
    expected = np.stack([np.diag(d) for d in ([1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1])])
    _close(m, expected, atol=1e-12)
    q = rot.matrix_to_quat(m)
    _close(np.abs(q[:, :3]), np.eye(3))


@both
@given(axis=axes(), angle=st.floats(0.0, math.pi - 1e-6))
def test_axis_angle_round_trip(rot: Any, axis: np.ndarray, angle: float) -> None:
    aa = axis * angle
    _close(rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(aa)), aa)
    _close(rot.quat_to_axis_angle(rot.axis_angle_to_quat(aa)), aa)


@both
@given(q=quats(), s1=_scale, s2=_scale, k=st.floats(-5.0, 5.0))
def test_scaled_6d_maps_to_the_same_rotation(
    rot: Any, q: np.ndarray, s1: float, s2: float, k: float
) -> None:
    m = rot.quat_to_matrix(q)
    d6 = rot.matrix_to_rot6d(m)
    np.testing.assert_array_equal(d6[:3], m[:, 0])  # first column first (c1, c2)
    np.testing.assert_array_equal(d6[3:], m[:, 1])
    # Gram-Schmidt ignores column lengths and any part of c2 along c1.
    c1, c2 = d6[:3], d6[3:]
    _close(rot.rot6d_to_matrix(np.concatenate([s1 * c1, s2 * c2 + k * c1])), m)


# --- algebra -------------------------------------------------------------------------------------


@both
@given(a=quats(), b=quats(), v=st.lists(_unit, min_size=3, max_size=3))
def test_quat_product_and_rotation_match_matrices(
    rot: Any, a: np.ndarray, b: np.ndarray, v: list[float]
) -> None:
    ma, mb = rot.quat_to_matrix(a), rot.quat_to_matrix(b)
    _close(rot.quat_to_matrix(rot.quat_mul(a, b)), ma @ mb)
    vec = np.array(v)
    _close(rot.quat_rotate(a, vec), ma @ vec)
    _close(rot.quat_to_matrix(rot.quat_conj(a)), ma.T)


@both
@given(a=quats(), b=quats(), t=st.floats(0.0, 1.0))
def test_slerp_moves_at_constant_speed(rot: Any, a: np.ndarray, b: np.ndarray, t: float) -> None:
    ma, mb = rot.quat_to_matrix(a), rot.quat_to_matrix(b)
    mt = rot.quat_to_matrix(rot.quat_slerp(a, b, t))
    total = rot.geodesic_angle(ma, mb)
    _close(rot.geodesic_angle(ma, mt), t * total, atol=1e-5)
    _close(rot.geodesic_angle(mt, mb), (1 - t) * total, atol=1e-5)


@both
def test_slerp_batched_t_and_identical_endpoints(rot: Any) -> None:
    q = rot.quat_normalize(np.random.default_rng(1).normal(size=(5, 4)))
    t = np.linspace(0, 1, 5)
    _same_rotation_quat(rot.quat_slerp(q, q, t), q)  # sin θ = 0 branch
    _same_rotation_quat(rot.quat_slerp(q, -q, 0.5), q)  # -q is the same rotation
    _close(rot.quat_slerp(5 * q, 2 * q, 0.5), q)  # unnormalised in, unit out


def test_slerp_of_one_pair_equals_the_batched_slerp() -> None:
    rng = np.random.default_rng(12)
    a = Rn.quat_normalize(rng.normal(size=(256, 4)))
    near = a + rng.normal(scale=rng.uniform(0, 0.05, size=(256, 1)), size=(256, 4))
    b = np.concatenate([Rn.quat_normalize(rng.normal(size=(128, 4))), near[128:]])
    b[:8] = -a[:8]  # the same rotation: sin θ = 0
    t = rng.uniform(size=256)
    for above in (1.0, 0.9995):
        batched = Rn.quat_slerp(a, b, t, above)
        one = np.stack([Rn.quat_slerp(a[i], 3 * b[i], t[i], above) for i in range(256)])
        np.testing.assert_allclose(one, batched, atol=1e-14, rtol=0)


@both
def test_slerp_nlerp_above_lerps_close_endpoints_only(rot: Any) -> None:
    a = rot.axis_angle_to_quat(np.array([0.0, 0.02, 0.0]))  # |dot| = cos(0.01) > 0.9995
    b = rot.axis_angle_to_quat(np.array([0.0, -0.02, 0.0]))
    lerp = 0.7 * a + 0.3 * b
    _close(rot.quat_slerp(a, b, 0.3, 0.9995), lerp / np.linalg.norm(lerp), atol=1e-15)
    far = rot.axis_angle_to_quat(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_array_equal(rot.quat_slerp(a, far, 0.3, 0.9995), rot.quat_slerp(a, far, 0.3))


def test_slerp_nlerp_above_twins_agree() -> None:
    rng = np.random.default_rng(11)
    a = Rn.quat_normalize(rng.normal(size=(64, 4)))
    b = Rn.quat_normalize(a + rng.normal(scale=rng.uniform(0, 0.1, size=(64, 1)), size=(64, 4)))
    t = rng.uniform(size=64)
    got = Rn.quat_slerp(a, b, t, 0.9995)
    with torch.no_grad():
        ta, tb, tt = (torch.from_numpy(x) for x in (a, b, t))
        want = R.quat_slerp(ta, tb, tt, 0.9995).numpy()
    np.testing.assert_allclose(got, want, atol=1e-12, rtol=0)


@both
def test_yaw_matrix_turns_z_towards_x(rot: Any) -> None:
    yaw = np.array([0.0, 0.3, -2.0, math.pi])
    expected = Rn.axis_angle_to_matrix(yaw[:, None] * np.array([0.0, 1.0, 0.0]))
    _close(rot.yaw_matrix(yaw), expected, atol=1e-12)
    _close(rot.yaw_matrix(np.array(math.pi / 2)) @ np.array([0.0, 0.0, 1.0]), np.eye(3)[0])
    assert rot.yaw_matrix(np.zeros((2, 3))).shape == (2, 3, 3, 3)


@both
@given(axis=axes(), angle=st.floats(0.0, math.pi), q=quats())
def test_geodesic_angle_is_the_relative_angle(
    rot: Any, axis: np.ndarray, angle: float, q: np.ndarray
) -> None:
    base = rot.quat_to_matrix(q)
    turned = base @ rot.axis_angle_to_matrix(axis * angle)
    assert float(rot.geodesic_angle(base, turned)) == pytest.approx(angle, abs=TOL)


@both
@given(u=axes(), v=axes())
def test_rotation_between_maps_u_to_v(rot: Any, u: np.ndarray, v: np.ndarray) -> None:
    for target in (v, -u, u):  # general, antiparallel, identical
        m = rot.rotation_between(u, target)
        _assert_rotation_matrix(m)
        _close(m @ u, target)


@both
@given(u=axes())
def test_rotation_between_nearly_antiparallel(rot: Any, u: np.ndarray) -> None:
    # v is `gap` radians away from −u: the result must reach v, not stop at −u.
    side = _unit_rows(np.cross(u, _unit_rows(u + np.array([0.3, 0.5, -0.2]))))
    for gap in (1e-3, 4e-5, 1e-5, 3e-6, 1e-7, 1e-9, 0.0):
        v = -u * math.cos(gap) + side * math.sin(gap)
        _close(rot.rotation_between(u, v) @ u, v)


@both
def test_rotation_between_antiparallel_along_x(rot: Any) -> None:
    x = np.array([1.0, 0.0, 0.0])
    _close(rot.rotation_between(x, -x) @ x, -x)


@both
@given(q=quats(), noise=st.floats(0.0, 0.1))
def test_orthonormalize_projects_onto_rotations(rot: Any, q: np.ndarray, noise: float) -> None:
    m = rot.quat_to_matrix(q)
    noisy = m + noise * np.random.default_rng(int(noise * 1e6)).normal(size=(3, 3))
    _assert_rotation_matrix(rot.orthonormalize(noisy))
    _close(rot.orthonormalize(m), m)


# --- batch shapes, agreement, gradients ----------------------------------------------------------


@both
@pytest.mark.parametrize("shape", [(), (5,), (2, 3), (2, 1, 4)])
def test_any_leading_batch_shape(rot: Any, shape: tuple[int, ...]) -> None:
    q = np.random.default_rng(2).normal(size=(*shape, 4))
    m = rot.quat_to_matrix(q)
    assert m.shape == (*shape, 3, 3)
    assert rot.matrix_to_quat(m).shape == (*shape, 4)
    assert rot.matrix_to_rot6d(m).shape == (*shape, 6)
    assert rot.rot6d_to_matrix(rot.matrix_to_rot6d(m)).shape == (*shape, 3, 3)
    assert rot.matrix_to_axis_angle(m).shape == (*shape, 3)
    assert rot.geodesic_angle(m, m).shape == shape
    assert rot.orthonormalize(m).shape == (*shape, 3, 3)
    assert rot.quat_slerp(q, q, 0.25).shape == (*shape, 4)


def _random_args(name: str, rng: np.random.Generator) -> list[Any]:
    """Inputs for `name`: unnormalised quaternions and 6D, axis-angle beyond π, noisy matrices."""
    n = 64
    quat, vec, d6 = rng.normal(size=(n, 4)), rng.normal(size=(n, 3)), rng.normal(size=(n, 6))
    mat = Rn.quat_to_matrix(rng.normal(size=(n, 4)))
    if name in ("quat_mul", "quat_slerp"):
        return [quat, rng.normal(size=(n, 4))] + ([rng.uniform(size=n)] if "slerp" in name else [])
    if name == "quat_rotate":
        return [quat, vec]
    if name in ("axis_angle_to_quat", "axis_angle_to_matrix", "normalize", "rotation_between"):
        aa = vec * rng.uniform(0, 4, size=(n, 1))
        return [aa, rng.normal(size=(n, 3))] if name == "rotation_between" else [aa]
    if name.startswith("rot6d"):
        return [d6]
    if name == "orthonormalize":
        return [mat + 0.1 * rng.normal(size=(n, 3, 3))]
    if name == "yaw_matrix":
        return [rng.uniform(-4, 4, size=n)]
    if name == "geodesic_angle":
        return [mat, Rn.quat_to_matrix(rng.normal(size=(n, 4)))]
    if name.startswith("matrix"):
        return [mat]
    return [quat]


@pytest.mark.parametrize("name", NAMES)
def test_numpy_and_torch_agree_on_random_inputs(name: str) -> None:
    args = _random_args(name, np.random.default_rng(NAMES.index(name)))
    got = getattr(Rn, name)(*args)
    assert isinstance(got, np.ndarray) and got.dtype == np.float64
    np.testing.assert_allclose(got, getattr(TorchAsNumpy(), name)(*args), atol=1e-12, rtol=0)


def test_the_twins_have_the_same_functions() -> None:
    def public(module: Any) -> set[str]:
        own = (
            n for n, v in vars(module).items() if getattr(v, "__module__", "") == module.__name__
        )
        return {n for n in own if not n.startswith("_")}

    assert public(R) == set(NAMES) and public(Rn) == set(NAMES) | NUMPY_ONLY


def test_numpy_twin_takes_lists_and_float32() -> None:
    q32 = np.array([[0.1, 0.2, 0.3, 0.9]], dtype=np.float32)
    assert Rn.quat_to_matrix(q32).dtype == np.float64
    _close(Rn.quat_rotate([0.0, 0.0, 0.0, 2.0], [1.0, 2.0, 3.0]), np.array([1.0, 2.0, 3.0]))


def test_gradients_are_correct_and_finite() -> None:
    g = torch.Generator().manual_seed(3)
    q = torch.randn(4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    d6 = torch.randn(4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    aa = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(R.quat_to_matrix, (q,))
    assert torch.autograd.gradcheck(R.rot6d_to_matrix, (d6,))
    assert torch.autograd.gradcheck(R.axis_angle_to_matrix, (aa,))
    assert torch.autograd.gradcheck(lambda x: R.matrix_to_axis_angle(R.quat_to_matrix(x)), (q,))
    # At (and next to) the identity the gradient of axis-angle → matrix stays finite.
    for scale in (0.0, 1e-8):
        tiny = torch.full((1, 3), scale, dtype=torch.float64, requires_grad=True)
        R.axis_angle_to_matrix(tiny).sum().backward()
        assert tiny.grad is not None and torch.isfinite(tiny.grad).all()


def test_geodesic_angle_gradient_is_finite_at_zero() -> None:
    aa = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    eye = torch.eye(3, dtype=torch.float64)[None]
    R.geodesic_angle(eye, R.axis_angle_to_matrix(aa)).sum().backward()
    assert aa.grad is not None and torch.isfinite(aa.grad).all()


# --- numpy-only Euler helpers -------------------------------------------------------------------


def test_euler_to_matrix_is_intrinsic_in_the_given_order() -> None:
    angles = np.array([30.0, -45.0, 60.0])
    rx = Rn.axis_angle_to_matrix(np.array([math.radians(30), 0, 0]))
    ry = Rn.axis_angle_to_matrix(np.array([0, math.radians(-45), 0]))
    rz = Rn.axis_angle_to_matrix(np.array([0, 0, math.radians(60)]))
    np.testing.assert_allclose(Rn.euler_to_matrix(angles, "XYZ"), rx @ ry @ rz, atol=1e-12)
    np.testing.assert_allclose(Rn.euler_to_matrix(angles[::-1], "zyx"), rz @ ry @ rx, atol=1e-12)
    batch = Rn.euler_to_matrix(np.zeros((4, 2, 3)), "YXZ")
    np.testing.assert_allclose(batch, np.broadcast_to(np.eye(3), (4, 2, 3, 3)))
    with pytest.raises(ValueError, match="axis"):
        Rn.euler_to_matrix(angles, "XYW")


@given(a=quats(), b=quats())
def test_quat_mul_floats_is_quat_mul(a: np.ndarray, b: np.ndarray) -> None:
    got = Rn.quat_mul_floats(tuple(a.tolist()), tuple(b.tolist()))
    assert all(isinstance(x, float) for x in got)
    scale = max(1.0, float(np.linalg.norm(a) * np.linalg.norm(b)))  # rounding grows with |a||b|
    np.testing.assert_allclose(got, Rn.quat_mul(a, b), rtol=0, atol=1e-11 * scale)


@given(axis=axes(), angle=st.floats(-2 * math.pi, 2 * math.pi))
def test_rodrigues_is_axis_angle_to_matrix(axis: np.ndarray, angle: float) -> None:
    _close(Rn.rodrigues(axis, np.float64(angle)), Rn.axis_angle_to_matrix(axis * angle), 1e-12)
    batch = Rn.rodrigues(np.broadcast_to(axis, (2, 4, 3)), np.full((2, 4), angle))
    assert batch.shape == (2, 4, 3, 3)


@given(u=axes(), v=axes(), su=_scale, sv=_scale)
def test_swing_maps_u_to_v(u: np.ndarray, v: np.ndarray, su: float, sv: float) -> None:
    m = Rn.swing(su * u, sv * v)
    _assert_rotation_matrix(m)
    if np.linalg.norm(np.cross(u, v)) > 1e-9:
        _close(m @ u, v)


def test_swing_leaves_parallel_and_antiparallel_pairs_alone() -> None:
    u = np.array([[0.0, 2.0, 0.0], [0.3, -0.4, 1.2]])
    np.testing.assert_array_equal(Rn.swing(u, 3 * u), np.broadcast_to(np.eye(3), (2, 3, 3)))
    np.testing.assert_array_equal(Rn.swing(u, -u), np.broadcast_to(np.eye(3), (2, 3, 3)))


def _euler_cases() -> np.ndarray:
    """Random rotations and gimbal-locked ones (middle angle ±90°)."""
    rng = np.random.default_rng(13)
    angles = rng.uniform(-180, 180, size=(40, 3))
    angles[:, 1] = rng.uniform(-89, 89, size=40)  # the middle angle's range is [-90, 90]
    angles[::4, 1] = 90.0
    angles[1::4, 1] = -90.0
    return angles


@pytest.mark.parametrize(
    ("fn", "order"), [(Rn.matrix_to_euler_zxy, "ZXY"), (Rn.matrix_to_euler_yxz, "YXZ")]
)
def test_matrix_to_euler_inverts_euler_to_matrix(fn: Callable[..., np.ndarray], order: str) -> None:
    m = Rn.euler_to_matrix(_euler_cases(), order)
    angles = fn(m)
    assert angles.shape == (40, 3)
    _close(Rn.euler_to_matrix(angles, order), m, atol=1e-9)
    free = np.abs(np.abs(_euler_cases()[:, 1]) - 90.0) > 1e-6
    _close(angles[free], _euler_cases()[free], atol=1e-9)
    assert np.all(angles[~free][:, 2] == 0.0)  # locked: the last angle is set to 0
