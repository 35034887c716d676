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
    """

    unet: UNetOptions = field(default_factory=UNetOptions)
    num_train_timesteps: int = 100
    sampler: str = "ddim"
    inference_steps: int = 10

    def __post_init__(self) -> None:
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

    # ---- training ---------------------------------------------------------------------
    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        b = self.check_batch(batch, need_action=True)
        actions = self.action_normalizer.normalize(batch["action"])
        prev = self.action_normalizer.normalize(batch["prev_action"]) if self.uses_history else None
        feature = self.encode_obs(batch)
        noise = torch.randn_like(actions)
        steps = torch.randint(0, self.options.num_train_timesteps, (b,), device=actions.device)
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        return F.mse_loss(self.predict_noise(noisy, steps, feature, prev), noise)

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
