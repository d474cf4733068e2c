"""PointNet++-style scene encoder in pure torch (no compiled extensions).

Two set-abstraction levels (farthest point sampling → ball query grouping → shared MLP on
[relative xyz / radius ‖ features] → max-pool over the group) and a global level (MLP over all
remaining centroids → max-pool) map a cropped scene (B, P, 3) to one feature (B, out_dim).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from model.config import SceneConfig


@dataclass(frozen=True)
class SetAbstraction:
    """One level: `centroids` sampled by FPS, `k` neighbours within `radius` (m), MLP widths."""

    centroids: int
    radius: float
    k: int
    mlp: tuple[int, ...]


def default_levels(n_points: int, width: int = 64) -> tuple[SetAbstraction, SetAbstraction]:
    """Two levels scaled to the crop size: P/8 centroids at 0.2 m, then P/32 at 0.5 m."""
    return (
        SetAbstraction(max(1, n_points // 8), 0.2, 16, (width // 2, width // 2, width)),
        SetAbstraction(max(1, n_points // 32), 0.5, 16, (width, width, 2 * width)),
    )


def farthest_point_sample(xyz: Tensor, m: int) -> Tensor:
    """Indices (B, m) of m points picked greedily farthest from those already picked.

    Starts at index 0 (crops are randomly ordered, so that is a random point); O(m·P). The loop
    is sequential, so on the CPU it runs in numpy: on these small arrays a numpy op costs a tenth
    of a torch op, and the scene re-encode (the service's slowest frame) is mostly this loop.
    """
    m = min(m, xyz.shape[1])
    with torch.no_grad():
        if xyz.device.type == "cpu":
            return torch.from_numpy(_fps_numpy(xyz.detach().numpy(), m))
        return _fps_torch(xyz, m)


def _fps_numpy(xyz: np.ndarray, m: int) -> np.ndarray:
    b, p, _ = xyz.shape
    x, y, z = (np.ascontiguousarray(xyz[..., k]) for k in range(3))  # (B, P) each
    idx = np.zeros((b, m), dtype=np.int64)
    nearest = np.full((b, p), np.inf, dtype=xyz.dtype)
    last = np.zeros(b, dtype=np.int64)
    rows = np.arange(b)
    for i in range(m):
        idx[:, i] = last
        # (dx² + dy²) + dz²: the order torch's sum over the last axis adds them in
        d = np.square(x - x[rows, last, None])
        d += np.square(y - y[rows, last, None])
        d += np.square(z - z[rows, last, None])
        np.minimum(nearest, d, out=nearest)
        last = nearest.argmax(axis=1)
    return idx


def _fps_torch(xyz: Tensor, m: int) -> Tensor:
    b, p, _ = xyz.shape
    idx = torch.zeros(b, m, dtype=torch.long, device=xyz.device)
    nearest = torch.full((b, p), float("inf"), device=xyz.device, dtype=xyz.dtype)
    last = torch.zeros(b, dtype=torch.long, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    for i in range(m):
        idx[:, i] = last
        d = ((xyz - xyz[rows, last].unsqueeze(1)) ** 2).sum(-1)
        nearest = torch.minimum(nearest, d)
        last = nearest.argmax(dim=1)
    return idx


def ball_query(xyz: Tensor, centers: Tensor, radius: float, k: int) -> Tensor:
    """Indices (B, S, k) of up to k nearest points within radius of each center.

    Neighbours beyond the radius are replaced by the nearest one (the center itself when it is a
    scene point), so every group has k members, as in PointNet++.
    """
    k = min(k, xyz.shape[1])
    with torch.no_grad():
        d = torch.cdist(centers, xyz)  # (B, S, P)
        dist, idx = d.topk(k, dim=-1, largest=False)
        far = dist > radius
        idx = torch.where(far, idx[..., :1].expand_as(idx), idx)
    return idx


def gather(x: Tensor, idx: Tensor) -> Tensor:
    """x (B, P, C) gathered by idx (B, ...) → (B, ..., C)."""
    b = x.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return out.reshape(*idx.shape, x.shape[-1])


def mlp(widths: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(widths):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.GELU()]
    return nn.Sequential(*layers)


class SALayer(nn.Module):
    def __init__(self, level: SetAbstraction, in_features: int) -> None:
        super().__init__()
        self.level = level
        self.mlp = mlp((3 + in_features, *level.mlp))

    def forward(self, xyz: Tensor, feats: Tensor | None) -> tuple[Tensor, Tensor]:
        lv = self.level
        centers_idx = farthest_point_sample(xyz, lv.centroids)
        centers = gather(xyz, centers_idx)  # (B, S, 3)
        group_idx = ball_query(xyz, centers, lv.radius, lv.k)  # (B, S, k)
        rel = (gather(xyz, group_idx) - centers.unsqueeze(2)) / lv.radius
        x = rel if feats is None else torch.cat([rel, gather(feats, group_idx)], dim=-1)
        return centers, self.mlp(x).amax(dim=2)


class SceneEncoder(nn.Module):
    """(B, P, 3) window-frame scene points → (B, out_dim).

    Absolute coordinates enter the global level, so the floor's height relative to the trackers
    (which share the window frame) is visible to the model.
    """

    def __init__(
        self,
        out_dim: int = 256,
        n_points: int = 4096,
        levels: Sequence[SetAbstraction] | None = None,
        width: int = 64,
    ) -> None:
        super().__init__()
        self.out_dim = out_dim
        self.n_points = n_points
        levels = tuple(levels) if levels is not None else default_levels(n_points, width)
        if not levels:
            raise ValueError("SceneEncoder needs at least one set-abstraction level")
        self.layers = nn.ModuleList()
        c = 0
        for lv in levels:
            self.layers.append(SALayer(lv, c))
            c = lv.mlp[-1]
        self.global_mlp = mlp((3 + c, 2 * c, 2 * c))
        self.head = nn.Linear(2 * c, out_dim)

    @classmethod
    def from_config(cls, cfg: SceneConfig) -> SceneEncoder:
        return cls(out_dim=cfg.out_dim, n_points=cfg.n_points)

    def forward(self, points: Tensor) -> Tensor:
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"SceneEncoder: expected points (B, P, 3), got {tuple(points.shape)}")
        xyz, feats = self.layers[0](points, None)
        for layer in self.layers[1:]:
            xyz, feats = layer(xyz, feats)
        g = self.global_mlp(torch.cat([xyz, feats], dim=-1)).amax(dim=1)
        return self.head(g)
