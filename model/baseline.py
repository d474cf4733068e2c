"""AvatarPoser-style baseline: a transformer over the sparse-signal window regressing the 22
rotations directly (no prior, no diffusion, no scene), for comparison through the same sampler.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.batch import Batch
from model.config import FEATURE_DIM, MOTION_DIM, ModelConfig, SamplerConfig, TrainConfig
from model.diffusion import Generators
from model.guidance import HEAD_POS, fk_positions, motion_to_joints
from model.layers import frame_positions, masked_mean, transformer_stack
from model.skeleton import load_body


class Baseline(nn.Module):
    kind = "baseline"
    offsets: Tensor
    feat_mean: Tensor
    feat_std: Tensor

    def __init__(self, cfg: ModelConfig, sampling: SamplerConfig | None = None) -> None:
        """sampling: the sampler's defaults for these weights (a checkpoint's sampler section)."""
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.sampling = SamplerConfig() if sampling is None else sampling
        self.sampling.check_for(cfg)
        b = cfg.baseline
        self.embed = nn.Linear(FEATURE_DIM, b.d_model)
        self.encoder = transformer_stack(
            b.d_model, b.n_layers, b.n_heads, b.ff_dim, b.dropout, "gelu"
        )
        self.out = nn.Linear(b.d_model, MOTION_DIM)
        offsets = torch.tensor(load_body("neutral").offsets, dtype=torch.float32)
        self.register_buffer("offsets", offsets)
        self.register_buffer("feat_mean", torch.zeros(FEATURE_DIM))
        self.register_buffer("feat_std", torch.ones(FEATURE_DIM))

    def set_feature_stats(self, mean: Tensor, std: Tensor) -> None:
        if mean.shape != (FEATURE_DIM,) or std.shape != (FEATURE_DIM,):
            raise ValueError(f"feature stats must be ({FEATURE_DIM},) each")
        self.feat_mean.copy_(mean)
        self.feat_std.copy_(std.clamp_min(1e-3))

    def predict(self, features: Tensor) -> Tensor:
        """Motion (B, N, 132) from the window's signal (B, N, 54)."""
        x = self.embed((features - self.feat_mean) / self.feat_std)
        x = x + frame_positions(x.shape[1], x.shape[2], x.device)
        return self.out(self.encoder(x))

    def loss(self, batch: Batch, tc: TrainConfig) -> tuple[Tensor, dict[str, float]]:
        """Rotation regression + FK geometric loss (pelvis-relative joints)."""
        pred = self.predict(batch.features)
        rec = masked_mean((pred - batch.motion).square(), batch.mask)
        fk_pred = fk_positions(pred, self.offsets)
        fk_true = fk_positions(batch.motion, self.offsets)
        fk = masked_mean((fk_pred - fk_true).square(), batch.mask)
        total = tc.w_rec * rec + tc.w_fk * fk
        return total, {"rec": float(rec.detach()), "fk": float(fk.detach())}

    # The sampler interface (see model.sampler.WindowModel): no scene, known frames kept as given.

    @property
    def uses_scene(self) -> bool:
        return False

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None:
        return None

    def sample(
        self,
        features: Tensor,
        scene_points: Tensor | None = None,
        known: Tensor | None = None,
        known_mask: Tensor | None = None,
        generator: Generators = None,
        *,
        scene_feature: Tensor | None = None,
        sampling: SamplerConfig | None = None,
        valid: Tensor | None = None,
    ) -> Tensor:
        # `sampling` has nothing for a regressor. `valid` is not used: the regressor trains
        # attending padded frames (its loss skips them).
        with torch.no_grad():
            pred = self.predict(features)
        if known is not None and known_mask is not None:
            pred = torch.where(known_mask[..., None], known, pred)
        return pred

    def joints(self, motion: Tensor, features: Tensor) -> tuple[Tensor, Tensor]:
        return motion_to_joints(motion, features[..., HEAD_POS], self.offsets)
