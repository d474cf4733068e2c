"""PointNet++-style scene encoder: sampling, grouping, shapes and gradients."""

from __future__ import annotations

import pytest
import torch

from model.config import get_config
from model.scene_encoder import (
    SceneEncoder,
    SetAbstraction,
    _fps_numpy,
    _fps_torch,
    ball_query,
    farthest_point_sample,
    gather,
)


def test_fps_picks_spread_points() -> None:
    # Two tight clusters far apart: 2 FPS samples must land one in each.
    g = torch.Generator().manual_seed(0)
    a = torch.randn(1, 50, 3, generator=g) * 0.01
    b = torch.randn(1, 50, 3, generator=g) * 0.01 + 5.0
    pts = torch.cat([a, b], dim=1)
    idx = farthest_point_sample(pts, 2)
    assert idx.shape == (1, 2)
    assert idx[0, 0] < 50 <= idx[0, 1]
    assert len(set(farthest_point_sample(pts, 100)[0].tolist())) == 100


def test_ball_query_stays_in_radius() -> None:
    pts = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.15, 0, 0], [2.0, 0, 0]]])
    idx = ball_query(pts, pts[:, :1], radius=0.2, k=4)
    assert idx.shape == (1, 1, 4)
    # The point at 2 m is out of radius: replaced by the nearest (the center itself).
    assert sorted(idx[0, 0].tolist()) == [0, 0, 1, 2]
    assert torch.equal(gather(pts, idx)[0, 0, 0], pts[0, 0])


@pytest.mark.parametrize("name", ["tiny", "realtime"])
def test_encoder_shapes_from_config(name: str) -> None:
    cfg = get_config(name).model.scene
    enc = SceneEncoder.from_config(cfg)
    out = enc(torch.randn(2, cfg.n_points, 3))
    assert out.shape == (2, cfg.out_dim)
    assert torch.isfinite(out).all()


def test_encoder_gradients_reach_parameters_and_points() -> None:
    enc = SceneEncoder(out_dim=16, n_points=128, width=16)
    pts = (torch.rand(3, 128, 3) * 0.5).requires_grad_(True)  # dense enough for r = 0.2 m
    enc(pts).pow(2).sum().backward()
    assert pts.grad is not None and pts.grad.abs().sum() > 0
    for name, p in enc.named_parameters():
        assert p.grad is not None, name
    assert all(p.grad.abs().sum() > 0 for p in enc.parameters() if p.grad is not None)


def test_encoder_sees_the_floor_height() -> None:
    # Same layout shifted vertically must give a different feature (absolute heights matter).
    torch.manual_seed(0)
    enc = SceneEncoder(out_dim=8, n_points=64, width=8)
    pts = torch.rand(1, 64, 3)
    assert not torch.allclose(enc(pts), enc(pts + torch.tensor([0.0, 0.3, 0.0])))


def test_custom_levels_and_bad_input() -> None:
    levels = [SetAbstraction(16, 0.3, 8, (8, 16)), SetAbstraction(4, 0.6, 4, (16, 32))]
    enc = SceneEncoder(out_dim=5, n_points=40, levels=levels)
    assert enc(torch.randn(2, 40, 3)).shape == (2, 5)
    with pytest.raises(ValueError, match=r"expected points \(B, P, 3\)"):
        enc(torch.randn(40, 3))
    with pytest.raises(ValueError, match="at least one"):
        SceneEncoder(out_dim=5, n_points=40, levels=[])


def test_numpy_farthest_point_sampling_picks_the_torch_loops_indices() -> None:
    for seed in range(20):
        g = torch.Generator().manual_seed(seed)
        xyz = torch.rand(1 + seed % 3, 256, 3, generator=g) * torch.tensor([2.0, 2.2, 2.0])
        want = _fps_torch(xyz, 32)
        assert torch.equal(torch.from_numpy(_fps_numpy(xyz.numpy(), 32)), want)
