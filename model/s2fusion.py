"""The whole S²Fusion model: PAE, VAE prior, scene encoder, denoiser, diffusion and guidance.

Inputs are in the window frame (`model.signals.normalize_window`). The tracker signal is
standardised with statistics stored as buffers (set from the training data), so a checkpoint
carries them. Training is in three parts, in this order: "pae", "prior", "denoiser"
(`loss(part, batch)`; optimise `part_parameters(part)`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import torch
from torch import Tensor, nn

from model.batch import Batch
from model.config import FEATURE_DIM, MOTION_DIM, ModelConfig, SamplerConfig, TrainConfig
from model.denoiser import Denoiser
from model.diffusion import Diffusion, Generators, randn
from model.guidance import HEAD_POS, fk_positions, make_guidance, motion_to_joints
from model.layers import masked_mean
from model.pae import PeriodicAutoencoder
from model.prior import MotionPrior, kl_divergence
from model.scene_encoder import SceneEncoder
from model.skeleton import load_body

if TYPE_CHECKING:
    from model.runtime import WindowNets

Part = Literal["pae", "prior", "denoiser"]
PARTS: tuple[Part, ...] = ("pae", "prior", "denoiser")


def _first_unknown(known_mask: Tensor | None) -> int:
    """The first frame that some window of the batch does not know (0 without inpainting)."""
    if known_mask is None:
        return 0
    unknown = torch.nonzero(~known_mask.all(dim=0))
    return int(unknown[0, 0]) if len(unknown) else known_mask.shape[1] - 1


class S2Fusion(nn.Module):
    kind = "s2fusion"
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
        self.pae = PeriodicAutoencoder(cfg.pae, cfg.window, cfg.fps)
        cond_dim = FEATURE_DIM + (cfg.pae.channels if cfg.use_pae else 0)
        self.prior = MotionPrior(cfg.prior, cond_dim)
        self.scene_encoder = SceneEncoder.from_config(cfg.scene) if cfg.use_scene else None
        self.denoiser = Denoiser(
            cfg.denoiser, cond_dim, cfg.scene.out_dim if cfg.use_scene else None
        )
        self.diffusion = Diffusion(cfg.diffusion)
        offsets = torch.tensor(load_body("neutral").offsets, dtype=torch.float32)
        self.register_buffer("offsets", offsets)
        self.register_buffer("feat_mean", torch.zeros(FEATURE_DIM))
        self.register_buffer("feat_std", torch.ones(FEATURE_DIM))

    @property
    def uses_scene(self) -> bool:
        return self.scene_encoder is not None

    # --- condition ---------------------------------------------------------------------------

    def set_feature_stats(self, mean: Tensor, std: Tensor) -> None:
        """Standardisation of the 54-d signal (from the training windows); std is floored."""
        if mean.shape != (FEATURE_DIM,) or std.shape != (FEATURE_DIM,):
            raise ValueError(f"feature stats must be ({FEATURE_DIM},) each")
        self.feat_mean.copy_(mean)
        self.feat_std.copy_(std.clamp_min(1e-3))

    def normalize(self, features: Tensor) -> Tensor:
        return (features - self.feat_mean) / self.feat_std

    def condition(self, features: Tensor) -> tuple[Tensor, Tensor]:
        """Per-frame condition (B, N, C) and the normalised signal (B, N, 54)."""
        norm = self.normalize(features)
        if not self.cfg.use_pae:
            return norm, norm
        with torch.no_grad():  # the PAE is pre-trained and frozen for the other parts
            periodic = self.pae.features(norm)
        return torch.cat([norm, periodic], dim=-1), norm

    def encode_scene(self, scene_points: Tensor | None) -> Tensor | None:
        """Scene feature (B, out_dim), or None when this model does not use the scene."""
        if self.scene_encoder is None:
            return None
        if scene_points is None:
            raise ValueError("this model uses the scene (use_scene): pass scene_points")
        return self.scene_encoder(scene_points)

    def part_parameters(self, part: Part) -> list[nn.Parameter]:
        if part == "pae":
            return list(self.pae.parameters())
        if part == "prior":
            return list(self.prior.parameters())
        if part == "denoiser":
            scene = [] if self.scene_encoder is None else list(self.scene_encoder.parameters())
            return list(self.denoiser.parameters()) + scene
        raise ValueError(f"unknown part {part!r}; expected one of {PARTS}")

    # --- training ----------------------------------------------------------------------------

    def loss(self, part: Part, batch: Batch, tc: TrainConfig) -> tuple[Tensor, dict[str, float]]:
        if part == "pae":
            rec = self.pae.loss(self.normalize(batch.features))
            return rec, {"pae_rec": float(rec.detach())}
        target_fk = fk_positions(batch.motion, self.offsets)
        if part == "prior":
            cond, _ = self.condition(batch.features)
            rec_motion, mu, logvar = self.prior(batch.motion, cond, batch.mask)
            kl = kl_divergence(mu, logvar)
            rec = masked_mean((rec_motion - batch.motion).square(), batch.mask)
            fk = masked_mean(
                (fk_positions(rec_motion, self.offsets) - target_fk).square(), batch.mask
            )
            total = tc.w_kl * kl + tc.w_rec * rec + tc.w_fk * fk
            return total, {
                "kl": float(kl.detach()),
                "rec": float(rec.detach()),
                "fk": float(fk.detach()),
            }
        if part == "denoiser":
            return self._denoiser_loss(batch, target_fk, tc)
        raise ValueError(f"unknown part {part!r}; expected one of {PARTS}")

    def _denoiser_loss(
        self, batch: Batch, target_fk: Tensor, tc: TrainConfig
    ) -> tuple[Tensor, dict[str, float]]:
        pick = None
        if tc.prior_input > 0 and self.sampling.use_prior:
            pick = (torch.rand(batch.batch_size) < tc.prior_input).to(batch.motion.device)
            # The prior never saw the vertical world offset; at inference the floor anchor takes
            # it out, so these rows go without it too.
            batch = batch.without_world_offset(pick)
        cond, _ = self.condition(batch.features)
        t = self.diffusion.sample_t(batch.batch_size, None, tc.t_focus, tc.t_focus_max)
        t = t.to(batch.motion.device)
        x_t = self.diffusion.q_sample(batch.motion, t, torch.randn_like(batch.motion))
        if pick is not None and bool(pick.any()):
            t, x_t = self._prior_rows(t, x_t, cond, pick)
        scene = self.encode_scene(batch.scene_points)
        x0 = self.denoiser(x_t, t, cond, scene, batch.mask)
        simple = masked_mean((x0 - batch.motion).square(), batch.mask)
        fk = masked_mean((fk_positions(x0, self.offsets) - target_fk).square(), batch.mask)
        total = tc.w_simple * simple + tc.w_fk_denoiser * fk
        return total, {"simple": float(simple.detach()), "fk": float(fk.detach())}

    def _prior_rows(
        self, t: Tensor, x_t: Tensor, cond: Tensor, pick: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Rows `pick` (B,) bool replaced by the sampler's first input: the prior's sample (eval
        mode, no gradient: the prior is trained and frozen) at the sampler's t_start."""
        sp = self.sampling
        was_training = self.prior.training
        self.prior.eval()
        with torch.no_grad():
            x = self.prior.sample(cond[pick], None, 0, sp.temperature)
        self.prior.train(was_training)
        t_s = torch.full((x.shape[0],), sp.t_start, dtype=t.dtype, device=t.device)
        if sp.noise_init:
            x = self.diffusion.q_sample(x, t_s, torch.randn_like(x))
        t, x_t = t.clone(), x_t.clone()
        t[pick], x_t[pick] = t_s, x
        return t, x_t

    # --- inference ---------------------------------------------------------------------------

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
        nets: WindowNets | None = None,
    ) -> Tensor:
        """Motion (B, N, 132) for a window's signal (B, N, 54), by Algorithm 1.

        scene_points (B, P, 3) in the window frame; scene_feature: a cached encoder output to
        skip re-encoding; known/known_mask: frames to keep (inpainting); generator: one, or one
        per window (each window's noise then independent of its batch); sampling: steps, start,
        prior temperature and guidance (None: `self.sampling`); valid (B, N) bool: False on padding
        (the sampler's cold start), which the denoiser then does not attend, as in training. The
        prior's decoder attends it, as in training.

        nets: the condition, scene encoder, prior decoder and denoiser as another runtime runs
        them (`model.runtime.make_nets`); None: this module's own, as always. Everything else
        (noise, inpainting, the K steps) is the same either way. Guided windows go through
        `nets` too: the networks run without gradients (under no_grad) either way; only the
        guidance losses need autograd (their gradient in x̂₀ goes through FK and the PAE's phase
        features), and they always run on this module's eager torch parts.
        """
        sp = self.sampling if sampling is None else sampling
        if features.dim() != 3 or features.shape[-1] != FEATURE_DIM:
            raise ValueError(f"features must be (B, N, {FEATURE_DIM}), got {tuple(features.shape)}")
        if nets is None:
            cond, norm = self.condition(features)
        else:
            with torch.no_grad():
                cond, norm = nets.condition(features)
        loss_fn = self._guidance(features, norm, scene_points, sp) if sp.guided else None
        # Known frames are overwritten at every step and in the result: without guidance (whose
        # losses read the whole window) the networks compute only frames from the first unknown.
        start = _first_unknown(known_mask) if loss_fn is None else 0
        with torch.no_grad():
            if scene_feature is None:
                encode = self.encode_scene if nets is None else nets.encode_scene
                scene_feature = encode(scene_points)
            if sp.use_prior:
                tau = sp.temperature
                if nets is None:
                    x_init = self.prior.sample(cond, generator, start, tau)
                else:  # the same noise as MotionPrior.sample, decoded by the runtime
                    z = randn((cond.shape[0], self.prior.latent_dim), generator).to(cond) * tau
                    x_init = nets.prior_decode(z, cond, start)
                t_start = sp.t_start
            else:  # ablation: plain diffusion from Gaussian noise at the last step
                x_init = features.new_zeros(*features.shape[:2], MOTION_DIM)
                t_start = self.cfg.diffusion.timesteps - 1

        denoise = self.denoiser if nets is None else nets.denoise

        def predict(x_t: Tensor, t: Tensor) -> Tensor:
            return denoise(x_t, t, cond, scene_feature, valid, start)

        return self.diffusion.sample(
            predict,
            x_init,
            steps=sp.steps,
            t_start=t_start,
            guidance=loss_fn,
            eta=sp.guidance.eta,
            known=known,
            known_mask=known_mask,
            generator=generator,
            noise_init=sp.noise_init or not sp.use_prior,
        )

    def _guidance(
        self, features: Tensor, norm: Tensor, scene_points: Tensor | None, sp: SamplerConfig
    ) -> Callable[[Tensor], Tensor] | None:
        g = sp.guidance
        phase = None
        if g.phase and self.cfg.use_pae:
            with torch.no_grad():
                upper = self.pae.phase_features(norm)
            phase = (g.beta, upper, lambda sig: self.pae.phase_features(self.normalize(sig)))
        return make_guidance(
            head_pos=features[..., HEAD_POS],
            offsets=self.offsets,
            scene_points=scene_points,
            penetration=(g.alpha, g.k, g.radius) if g.penetration else None,
            phase=phase,
            fps=self.cfg.fps,
        )

    def joints(self, motion: Tensor, features: Tensor) -> tuple[Tensor, Tensor]:
        """Global rotations and joint positions (window frame) of motion, placed by the head."""
        return motion_to_joints(motion, features[..., HEAD_POS], self.offsets)
