"""Denoiser: shapes, the scene and timestep tokens matter, masked frames are not attended."""

from __future__ import annotations

import pytest
import torch

from model.config import tiny
from model.denoiser import Denoiser
from tests.model.model_helpers import one_thread  # noqa: F401


def _net(scene: bool = True) -> Denoiser:
    torch.manual_seed(0)
    return Denoiser(tiny().model.denoiser, 57, 32 if scene else None).eval()


def test_shapes_and_conditioning() -> None:
    net = _net()
    x, cond, scene = torch.randn(2, 16, 132), torch.randn(2, 16, 57), torch.randn(2, 32)
    t = torch.tensor([3, 70])
    out = net(x, t, cond, scene)
    assert out.shape == (2, 16, 132)
    assert not torch.allclose(out, net(x, t, cond, scene + 1.0))  # the scene token is read
    assert not torch.allclose(out, net(x, torch.tensor([50, 10]), cond, scene))  # and the step
    with pytest.raises(ValueError, match="scene_feature"):
        net(x, t, cond, None)
    assert _net(scene=False)(x, t, cond).shape == (2, 16, 132)


def test_masked_frames_do_not_change_valid_outputs() -> None:
    net = _net()
    x, cond, scene = torch.randn(1, 16, 132), torch.randn(1, 16, 57), torch.randn(1, 32)
    mask = torch.ones(1, 16, dtype=torch.bool)
    mask[:, :4] = False
    y = x.clone()
    y[:, :4] = 50.0
    t = torch.tensor([20])
    a = net(x, t, cond, scene, mask)
    b = net(y, t, cond, scene, mask)
    torch.testing.assert_close(a[:, 4:], b[:, 4:])


def test_the_tail_only_path_takes_the_padding_mask() -> None:
    """Inference computes only frames from `start` on; with cold-start padding masked it must
    still give the full masked pass's numbers there."""
    net = _net()
    x, cond, scene = torch.randn(2, 16, 132), torch.randn(2, 16, 57), torch.randn(2, 32)
    mask = torch.ones(2, 16, dtype=torch.bool)
    mask[0, :6] = False  # one padded window batched with a full one
    t = torch.tensor([20, 40])
    with torch.inference_mode():
        full = net(x, t, cond, scene, mask)
        tail = net(x, t, cond, scene, mask, start=5)
        unmasked = net(x, t, cond, scene, None, start=5)
    assert not tail[:, :5].any()
    torch.testing.assert_close(tail[:, 5:], full[:, 5:], rtol=0, atol=1e-5)
    assert not torch.allclose(unmasked[0, 6:], full[0, 6:], atol=1e-3)  # the mask is applied
    torch.testing.assert_close(unmasked[1, 5:], full[1, 5:], rtol=0, atol=1e-5)
