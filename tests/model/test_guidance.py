"""Guidance: penetration loss geometry, gradients through FK to x̂₀, phase matching, sampling."""

from __future__ import annotations

import dataclasses

import torch

from model.guidance import (
    CONTACT_JOINTS,
    lower_body_signal,
    make_guidance,
    motion_to_joints,
    penetration_loss,
)
from model.rotations import matrix_to_rot6d
from model.s2fusion import S2Fusion
from model.skeleton import HEAD, load_body
from tests.model.model_helpers import one_thread, static_features, tiny_config  # noqa: F401

OFFSETS = torch.tensor(load_body("neutral").offsets, dtype=torch.float32)


def _rest_motion(b: int = 1, n: int = 4) -> torch.Tensor:
    return matrix_to_rot6d(torch.eye(3).expand(b, n, 22, 3, 3)).reshape(b, n, 132).clone()


def _floor(height: float, b: int = 1, x_min: float = -0.5) -> torch.Tensor:
    """A grid of points at y = height, 1 cm apart, x in [x_min, 0.5], z in [-0.5, 0.5]."""
    xs = torch.linspace(-0.5, 0.5, 101)
    gx, gz = torch.meshgrid(xs[xs >= x_min - 1e-6], xs, indexing="ij")
    pts = torch.stack([gx.flatten(), torch.full_like(gx.flatten(), height), gz.flatten()], -1)
    return pts.expand(b, -1, -1)


def test_motion_to_joints_puts_the_head_on_the_tracker() -> None:
    head = torch.tensor([0.3, 1.7, -0.2]).expand(1, 4, 3)
    _, joints = motion_to_joints(_rest_motion(), head, OFFSETS)
    torch.testing.assert_close(joints[..., HEAD, :], head)


def test_penetration_zero_away_from_geometry_and_positive_within_r() -> None:
    head = torch.tensor([0.0, 1.6, 0.0]).expand(1, 4, 3)
    _, joints = motion_to_joints(_rest_motion(), head, OFFSETS)
    ankle_y = float(joints[0, 0, 7, 1])  # left ankle (+X side); the patch lies under it only
    far = penetration_loss(joints, _floor(ankle_y - 0.5, x_min=0.0), k=4, radius=0.02)
    assert float(far) == 0.0
    near = penetration_loss(joints, _floor(ankle_y - 0.01, x_min=0.0), k=4, radius=0.02)
    assert float(near) > 0.0
    # Closer contact costs more, and only the knees and ankles count.
    closer = penetration_loss(joints, _floor(ankle_y - 0.002, x_min=0.0), k=4, radius=0.02)
    assert float(closer) > float(near)
    moved = joints.clone()
    moved[..., list(CONTACT_JOINTS), :] += 1.0
    assert float(penetration_loss(moved, _floor(ankle_y - 0.01, x_min=0.0), 4, 0.02)) == 0.0


def test_penetration_gradient_reaches_the_motion_through_fk() -> None:
    head = torch.tensor([0.0, 1.6, 0.0]).expand(1, 4, 3)
    motion = _rest_motion().requires_grad_(True)
    _, joints = motion_to_joints(motion.detach(), head, OFFSETS)
    floor = _floor(float(joints[0, 0, 7, 1]) - 0.01, x_min=0.0)  # under the left ankle only
    loss_fn = make_guidance(
        head_pos=head, offsets=OFFSETS, scene_points=floor, penetration=(0.1, 4, 0.02),
        phase=None, fps=30.0,
    )  # fmt: skip
    assert loss_fn is not None
    loss = loss_fn(motion)
    (grad,) = torch.autograd.grad(loss, motion)
    per_joint = grad.reshape(1, 4, 22, 6).abs().sum(dim=(0, 1, 3))
    # The left ankle hangs off the chain from the head (placed on its tracker): the left hip and
    # knee and the spine move it; the right leg and the wrists do not.
    assert per_joint[[1, 4, 0, 3]].min() > 0
    assert per_joint[[2, 5, 20, 21]].max() == 0


def test_no_guidance_when_both_off_or_no_scene() -> None:
    head = torch.zeros(1, 4, 3)
    kwargs = {"head_pos": head, "offsets": OFFSETS, "fps": 30.0, "phase": None}
    assert make_guidance(scene_points=None, penetration=(0.1, 4, 0.02), **kwargs) is None
    assert make_guidance(scene_points=_floor(0.0), penetration=None, **kwargs) is None


def test_phase_guidance_gradient_through_fk_and_the_pae() -> None:
    torch.manual_seed(0)
    run = tiny_config()
    sp = run.sampler
    sp = dataclasses.replace(sp, guidance=dataclasses.replace(sp.guidance, phase=True))
    model = S2Fusion(run.model, sp).eval()
    n = run.model.window
    features = static_features(n)[None]
    motion = (_rest_motion(1, n) + 0.1 * torch.randn(1, n, 132)).requires_grad_(True)
    g_rot, joints = model.joints(motion, features)
    assert lower_body_signal(g_rot, joints, 30.0).shape == (1, n, 54)
    loss_fn = model._guidance(features, model.normalize(features), None, model.sampling)
    assert loss_fn is not None
    (grad,) = torch.autograd.grad(loss_fn(motion), motion)
    assert grad.abs().sum() > 0 and torch.isfinite(grad).all()


def test_guided_sampling_pushes_the_legs_out_of_the_floor() -> None:
    torch.manual_seed(0)
    run = tiny_config(use_scene=False)
    sp = run.sampler
    g = dataclasses.replace(sp.guidance, penetration=True, alpha=5.0, radius=0.05)
    model = S2Fusion(run.model, dataclasses.replace(sp, guidance=g)).eval()
    n = run.model.window
    features = static_features(n)[None]
    gen = torch.Generator().manual_seed(0)
    free = model.sample(features, None, generator=gen, sampling=model.sampling.unguided())
    _, joints = model.joints(free, features)
    floor = _floor(float(joints[0, :, 7, 1].mean()))
    gen = torch.Generator().manual_seed(0)
    guided = model.sample(features, floor, generator=gen)
    before = penetration_loss(joints, floor, 4, 0.05)
    after = penetration_loss(model.joints(guided, features)[1], floor, 4, 0.05)
    assert float(after) < float(before)
