"""Property tests of the rotation maths (model/rotations.py and its numpy front end)."""

from __future__ import annotations

import math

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


@st.composite
def quats(draw: st.DrawFn) -> torch.Tensor:
    """Random quaternions, deliberately not normalised (norm between 1e-3 and 1e3)."""
    q = torch.tensor([draw(_unit) for _ in range(4)], dtype=torch.float64)
    if q.norm() < 1e-2:
        q = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    return q / q.norm() * draw(_scale)


@st.composite
def axes(draw: st.DrawFn) -> torch.Tensor:
    v = torch.tensor([draw(_unit) for _ in range(3)], dtype=torch.float64)
    return v / v.norm() if v.norm() > 1e-2 else torch.tensor([0.0, 1.0, 0.0]).double()


def _edge_rotations() -> torch.Tensor:
    """Axis-angle edge cases: identity, 180° about each axis and random axes, tiny angles."""
    g = torch.Generator().manual_seed(7)
    rand_axes = R.normalize(torch.randn(4, 3, generator=g, dtype=torch.float64))
    eye3 = torch.eye(3, dtype=torch.float64)
    cases = [
        torch.zeros(1, 3, dtype=torch.float64),
        math.pi * eye3,
        math.pi * rand_axes,
        (math.pi - 1e-7) * rand_axes,
        1e-9 * rand_axes,
        1e-5 * eye3,
        torch.tensor([[0.0, 0.0, 1e-300]], dtype=torch.float64),
    ]
    return torch.cat(cases)


def _same_rotation_quat(a: torch.Tensor, b: torch.Tensor) -> None:
    """q and -q are the same rotation: compare up to sign."""
    a, b = R.normalize(a), R.normalize(b)
    dot = (a * b).sum(-1).abs()
    torch.testing.assert_close(dot, torch.ones_like(dot), atol=TOL, rtol=0)


def _assert_rotation_matrix(m: torch.Tensor) -> None:
    eye = torch.eye(3, dtype=m.dtype).expand_as(m)
    torch.testing.assert_close(m.transpose(-1, -2) @ m, eye, atol=TOL, rtol=0)
    torch.testing.assert_close(torch.det(m), torch.ones(m.shape[:-2]).double(), atol=TOL, rtol=0)


# --- round trips ---------------------------------------------------------------------------------


@given(q=quats())
def test_quat_matrix_round_trip(q: torch.Tensor) -> None:
    m = R.quat_to_matrix(q)
    _assert_rotation_matrix(m)
    back = R.matrix_to_quat(m)
    _same_rotation_quat(back, q)
    assert back[3] >= 0  # the representative with w >= 0
    torch.testing.assert_close(R.quat_to_matrix(back), m, atol=TOL, rtol=0)


def test_edge_cases_round_trip_through_every_form() -> None:
    aa = _edge_rotations()
    m = R.axis_angle_to_matrix(aa)
    _assert_rotation_matrix(m)
    for back in (
        R.quat_to_matrix(R.matrix_to_quat(m)),
        R.axis_angle_to_matrix(R.matrix_to_axis_angle(m)),
        R.rot6d_to_matrix(R.matrix_to_rot6d(m)),
        R.quat_to_matrix(R.rot6d_to_quat(R.quat_to_rot6d(R.matrix_to_quat(m)))),
    ):
        torch.testing.assert_close(back, m, atol=TOL, rtol=0)
    # Angles survive (π stays π; tiny angles stay tiny, not 0 or NaN).
    angle = R.matrix_to_axis_angle(m).norm(dim=-1)
    torch.testing.assert_close(angle, aa.norm(dim=-1), atol=TOL, rtol=0)


def test_180_degrees_about_each_axis_is_exact() -> None:
    m = R.axis_angle_to_matrix(math.pi * torch.eye(3, dtype=torch.float64))
    expected = torch.stack([torch.diag(torch.tensor(d)) for d in ([1.0, -1, -1], [-1, 1, -1])])
    expected = torch.cat([expected, torch.diag(torch.tensor([-1.0, -1, 1]))[None]]).double()
    torch.testing.assert_close(m, expected, atol=1e-12, rtol=0)
    q = R.matrix_to_quat(m)
    torch.testing.assert_close(q[:, :3].abs(), torch.eye(3, dtype=torch.float64), atol=TOL, rtol=0)


@given(axis=axes(), angle=st.floats(0.0, math.pi - 1e-6))
def test_axis_angle_round_trip(axis: torch.Tensor, angle: float) -> None:
    aa = axis * angle
    back = R.matrix_to_axis_angle(R.axis_angle_to_matrix(aa))
    torch.testing.assert_close(back, aa, atol=TOL, rtol=0)
    torch.testing.assert_close(R.quat_to_axis_angle(R.axis_angle_to_quat(aa)), aa, atol=TOL, rtol=0)


@given(q=quats(), s1=_scale, s2=_scale, k=st.floats(-5.0, 5.0))
def test_scaled_6d_maps_to_the_same_rotation(
    q: torch.Tensor, s1: float, s2: float, k: float
) -> None:
    m = R.quat_to_matrix(q)
    d6 = R.matrix_to_rot6d(m)
    torch.testing.assert_close(d6[:3], m[:, 0])  # first column first (c1, c2)
    torch.testing.assert_close(d6[3:], m[:, 1])
    # Gram-Schmidt ignores column lengths and any part of c2 along c1.
    c1, c2 = d6[:3], d6[3:]
    scaled = torch.cat([s1 * c1, s2 * c2 + k * c1])
    torch.testing.assert_close(R.rot6d_to_matrix(scaled), m, atol=TOL, rtol=0)


# --- algebra -------------------------------------------------------------------------------------


@given(a=quats(), b=quats(), v=st.lists(_unit, min_size=3, max_size=3))
def test_quat_product_and_rotation_match_matrices(
    a: torch.Tensor, b: torch.Tensor, v: list[float]
) -> None:
    ma, mb = R.quat_to_matrix(a), R.quat_to_matrix(b)
    torch.testing.assert_close(R.quat_to_matrix(R.quat_mul(a, b)), ma @ mb, atol=TOL, rtol=0)
    vec = torch.tensor(v, dtype=torch.float64)
    torch.testing.assert_close(R.quat_rotate(a, vec), ma @ vec, atol=TOL, rtol=0)
    torch.testing.assert_close(R.quat_to_matrix(R.quat_conj(a)), ma.T, atol=TOL, rtol=0)


@given(a=quats(), b=quats(), t=st.floats(0.0, 1.0))
def test_slerp_moves_at_constant_speed(a: torch.Tensor, b: torch.Tensor, t: float) -> None:
    ma, mb = R.quat_to_matrix(a), R.quat_to_matrix(b)
    mt = R.quat_to_matrix(R.quat_slerp(a, b, t))
    total = R.geodesic_angle(ma, mb)
    torch.testing.assert_close(R.geodesic_angle(ma, mt), t * total, atol=1e-5, rtol=0)
    torch.testing.assert_close(R.geodesic_angle(mt, mb), (1 - t) * total, atol=1e-5, rtol=0)


def test_slerp_batched_t_and_identical_endpoints() -> None:
    q = R.quat_normalize(torch.randn(5, 4, dtype=torch.float64))
    t = torch.linspace(0, 1, 5, dtype=torch.float64)
    _same_rotation_quat(R.quat_slerp(q, q, t), q)  # sin θ = 0 branch
    _same_rotation_quat(R.quat_slerp(q, -q, 0.5), q)  # -q is the same rotation


@given(axis=axes(), angle=st.floats(0.0, math.pi), q=quats())
def test_geodesic_angle_is_the_relative_angle(
    axis: torch.Tensor, angle: float, q: torch.Tensor
) -> None:
    base = R.quat_to_matrix(q)
    turned = base @ R.axis_angle_to_matrix(axis * angle)
    assert float(R.geodesic_angle(base, turned)) == pytest.approx(angle, abs=TOL)


@given(u=axes(), v=axes())
def test_rotation_between_maps_u_to_v(u: torch.Tensor, v: torch.Tensor) -> None:
    for target in (v, -u, u):  # general, antiparallel, identical
        m = R.rotation_between(u, target)
        _assert_rotation_matrix(m)
        torch.testing.assert_close(m @ u, target, atol=TOL, rtol=0)


@given(u=axes())
def test_rotation_between_nearly_antiparallel(u: torch.Tensor) -> None:
    # v is `gap` radians away from −u: the result must reach v, not stop at −u.
    side = R.normalize(torch.linalg.cross(u, R.normalize(u + torch.tensor([0.3, 0.5, -0.2]))))
    for gap in (1e-3, 4e-5, 1e-5, 3e-6, 1e-7, 1e-9, 0.0):
        v = -u * math.cos(gap) + side.double() * math.sin(gap)
        torch.testing.assert_close(R.rotation_between(u, v) @ u, v, atol=TOL, rtol=0)


def test_rotation_between_antiparallel_along_x() -> None:
    x = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(R.rotation_between(x, -x) @ x, -x, atol=TOL, rtol=0)


@given(q=quats(), noise=st.floats(0.0, 0.1))
def test_orthonormalize_projects_onto_rotations(q: torch.Tensor, noise: float) -> None:
    m = R.quat_to_matrix(q)
    g = torch.Generator().manual_seed(int(noise * 1e6))
    noisy = m + noise * torch.randn(3, 3, generator=g, dtype=torch.float64)
    fixed = R.orthonormalize(noisy)
    _assert_rotation_matrix(fixed)
    torch.testing.assert_close(R.orthonormalize(m), m, atol=TOL, rtol=0)


# --- batch shapes, gradients, numpy ---------------------------------------------------------------


@pytest.mark.parametrize("shape", [(), (5,), (2, 3), (2, 1, 4)])
def test_any_leading_batch_shape(shape: tuple[int, ...]) -> None:
    q = torch.randn(*shape, 4, dtype=torch.float64)
    m = R.quat_to_matrix(q)
    assert m.shape == (*shape, 3, 3)
    assert R.matrix_to_quat(m).shape == (*shape, 4)
    assert R.matrix_to_rot6d(m).shape == (*shape, 6)
    assert R.rot6d_to_matrix(R.matrix_to_rot6d(m)).shape == (*shape, 3, 3)
    assert R.matrix_to_axis_angle(m).shape == (*shape, 3)
    assert R.geodesic_angle(m, m).shape == shape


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


def test_numpy_front_end_matches_torch() -> None:
    q = np.random.default_rng(0).normal(size=(6, 4))
    m = Rn.quat_to_matrix(q)
    assert isinstance(m, np.ndarray) and m.dtype == np.float64
    np.testing.assert_allclose(m, R.quat_to_matrix(torch.from_numpy(q)).numpy())
    np.testing.assert_allclose(Rn.quat_to_matrix(Rn.matrix_to_quat(m)), m, atol=TOL)
    unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(Rn.quat_slerp(q, q, 0.5), unit, atol=TOL)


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
