"""Diffusion Policy (Chi et al.): a denoising diffusion model over action windows.

pi(a_[W_t] | o_t, c) is trained with the DDPM epsilon objective on windows normalised to
[-1, 1] and sampled with diffusers' DDPM or DDIM schedulers. It is stateless: each window
depends only on the current observation. Diff-Control (`policy/diff_control.py`) is this
policy plus a transition model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from policy.base import Policy
from policy.config import PolicyConfig, options_from_dict
from policy.controlnet import ControlResiduals
from policy.errors import ConfigError
from policy.obs_encoder import ObservationEncoder
from policy.unet import ConditionalUnet1D, UNetOptions

SAMPLERS = ("ddim", "ddpm")


@dataclass
class DiffusionOptions:
    """Settings of the diffusion methods (`method_options` of their config).

    Attributes:
        unet: the U-Net's shape, `policy.unet.UNetOptions` (a dict of its fields is parsed).
        num_train_timesteps: length of the DDPM noise schedule (squaredcos_cap_v2).
        sampler: "ddim" (fast, deterministic given the start noise) or "ddpm".
        inference_steps: denoising steps at inference for DDIM; DDPM uses the full schedule
            unless this is smaller.
        target_weight: weight of an auxiliary loss that asks the image features to tell
            where the task's target is: a linear head reads the encoder's image feature and
            regresses ``batch["target_pos"]`` (the duck, normalised as the actions' x, y, z),
            MSE over the frames that see (``occluded`` False). ModAttn supervises its
            position slots the same way; 0 (the default, Chi et al.'s training) adds no head.
            Needs a camera. Diff-Control's stage two keeps its base's head frozen and adds no
            such loss.
    """

    unet: UNetOptions = field(default_factory=UNetOptions)
    num_train_timesteps: int = 100
    sampler: str = "ddim"
    inference_steps: int = 10
    target_weight: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.target_weight, bool) or not 0 <= self.target_weight < float("inf"):
            raise ConfigError(
                f"`target_weight` should be a number >= 0. Got target_weight={self.target_weight!r}."
            )
        if isinstance(self.unet, dict):
            self.unet = options_from_dict(UNetOptions, self.unet, "unet")
        if self.sampler not in SAMPLERS:
            raise ConfigError(
                f"Unknown sampler {self.sampler!r}; expected one of {', '.join(SAMPLERS)}."
            )
        if self.num_train_timesteps < 2:
            raise ConfigError(
                f"`num_train_timesteps` should be at least 2. Got num_train_timesteps={self.num_train_timesteps}."
            )
        if not 1 <= self.inference_steps <= self.num_train_timesteps:
            raise ConfigError(
                "`inference_steps` should be between 1 and num_train_timesteps="
                f"{self.num_train_timesteps}. Got inference_steps={self.inference_steps}."
            )


class DiffusionPolicy(Policy):
    """The stateless diffusion policy; see the module docstring."""

    stochastic = True
    #: the dataclass `method_options` is parsed into (Diff-Control extends it).
    options_class: type[DiffusionOptions] = DiffusionOptions

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.options = options_from_dict(self.options_class, config.method_options, config.method)
        self.unet_options = options_from_dict(UNetOptions, self.options.unet, config.method)
        self.unet_options.check_window(config.window)
        self.obs_encoder = ObservationEncoder(config)
        self.unet = ConditionalUnet1D(
            config.action_dim, self.obs_encoder.out_dim, self.unet_options
        )
        self.train_scheduler = self._scheduler("ddpm")
        self.target_head = None
        if self.options.target_weight > 0:
            if config.image_size is None:
                raise ConfigError("`target_weight` needs a camera image (image_size).")
            self.target_head = nn.Linear(config.image_features, 3)

    # ---- schedule ---------------------------------------------------------------------
    def _scheduler(self, sampler: str) -> DDPMScheduler | DDIMScheduler:
        kwargs = dict(
            num_train_timesteps=self.options.num_train_timesteps,
            beta_schedule="squaredcos_cap_v2",
            prediction_type="epsilon",
            clip_sample=True,
        )
        if sampler == "ddpm":
            return DDPMScheduler(**kwargs)
        if sampler == "ddim":
            return DDIMScheduler(**kwargs, set_alpha_to_one=True, steps_offset=0)
        raise ConfigError(f"Unknown sampler {sampler!r}; expected one of {', '.join(SAMPLERS)}.")

    # ---- features ---------------------------------------------------------------------
    def encode_obs(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, obs_dim) features of an observation batch."""
        state = self.state_normalizer.normalize(obs["state"]) if self.config.state_dim else None
        return self.obs_encoder(obs, state)

    def control(
        self,
        sample: torch.Tensor,
        cond: torch.Tensor,
        prev_norm: torch.Tensor | None,
    ) -> ControlResiduals | None:
        """Features added to the base U-Net; none for the stateless policy.

        cond: (B, cond_dim), the base's FiLM vector for this denoising step.
        """
        return None

    def predict_noise(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        obs_feature: torch.Tensor,
        prev_norm: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """eps for a noisy normalised window (B, W, A) at steps (B,), features (B, obs_dim)."""
        # The FiLM vector is computed once and shared by the transition model and the base.
        cond = self.unet.condition(timestep, obs_feature)
        control = self.control(sample, cond, prev_norm)
        return self.unet(sample, timestep, obs_feature, control, cond=cond)

    @torch.no_grad()
    def predict_target(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, 3) metres: where the auxiliary head reads the target in each frame."""
        if self.target_head is None:
            raise ConfigError("This policy has no target head (trained with target_weight 0).")
        self.check_batch(obs, need_action=False)
        read = self.target_head(self.obs_encoder.image_part(self.encode_obs(obs)))
        return self.unnormalize_position(read)

    # ---- training ---------------------------------------------------------------------
    #: whether `compute_loss` adds the target head's loss (Diff-Control's stage two, whose
    #: encoder and head are frozen, does not)
    trains_target_head = True

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        b = self.check_batch(batch, need_action=True)
        actions = self.action_normalizer.normalize(batch["action"])
        prev = self.action_normalizer.normalize(batch["prev_action"]) if self.uses_history else None
        feature = self.encode_obs(batch)
        noise = torch.randn_like(actions)
        steps = torch.randint(0, self.options.num_train_timesteps, (b,), device=actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        loss = F.mse_loss(self.predict_noise(noisy, steps, feature, prev), noise)
        if self.target_head is not None and self.trains_target_head:
            loss = loss + self.options.target_weight * self.target_loss(batch, feature, b)
        return loss

    def target_loss(self, batch: dict[str, torch.Tensor], feature: torch.Tensor, b: int):
        """MSE of the target head over the batch's frames that see (normalised units)."""
        labels = self.position_labels(batch, "target_pos", b)
        if labels is None:
            raise ConfigError(
                "`target_weight` needs batches with `target_pos` labels (the duck's position)."
            )
        read = self.target_head(self.obs_encoder.image_part(feature))
        sees = torch.ones(b, device=read.device)
        if "occluded" in batch:
            sees = (~batch["occluded"].bool()).float().to(read.device)
        # a batch of blocked frames only still enters the graph (zero weight), for DDP
        per_frame = ((read - labels) ** 2).mean(-1)
        return (per_frame * sees).sum() / sees.sum().clamp(min=1.0)

    # ---- inference --------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        sampler: str | None = None,
    ) -> torch.Tensor:
        """(B, N, W, A) windows in raw units; N samples per observation in one batched call.

        `steps` and `sampler` override the configured inference settings.
        """
        cfg = self.config
        if num_samples < 1:
            raise ConfigError(f"`num_samples` should be at least 1. Got num_samples={num_samples}.")
        b = self.check_batch(obs, need_action=False)
        prev_norm = None
        if prev_action is not None and self.uses_history:
            self.check_prev_action(prev_action, b)
            prev_norm = self.action_normalizer.normalize(prev_action).repeat_interleave(
                num_samples, 0
            )
        feature = self.encode_obs(obs).repeat_interleave(num_samples, 0)
        sampler = sampler or self.options.sampler
        scheduler = self._scheduler(sampler)
        if steps is None:
            # DDPM's default is its full schedule; DDIM's the configured few steps.
            steps = (
                self.options.num_train_timesteps
                if sampler == "ddpm"
                else self.options.inference_steps
            )
        n_steps = steps
        if not 1 <= n_steps <= self.options.num_train_timesteps:
            raise ConfigError(
                f"Denoising steps should be between 1 and {self.options.num_train_timesteps}. Got {n_steps}."
            )
        scheduler.set_timesteps(n_steps)
        device = feature.device
        gen_device = generator.device if generator is not None else device
        x = torch.randn(
            (b * num_samples, cfg.window, cfg.action_dim), generator=generator, device=gen_device
        ).to(device)
        for t in scheduler.timesteps:
            timestep = torch.full((x.shape[0],), int(t), device=device, dtype=torch.long)
            eps = self.predict_noise(x, timestep, feature, prev_norm)
            x = scheduler.step(eps, t, x, generator=generator).prev_sample
        x = self.action_normalizer.unnormalize(x.clamp(-1.0, 1.0))
        return x.reshape(b, num_samples, cfg.window, cfg.action_dim)
