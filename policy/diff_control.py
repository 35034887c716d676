"""Diff-Control: Diffusion Policy made stateful by a ControlNet transition model.

The base Diffusion Policy (frozen in stage two) reads the observation; the transition model
(`policy.controlnet.ControlNet1D`) reads the previous window a_[W_{t-h}] and steers the base's
denoising through zero convolutions. Training is two-stage: train the base as
`diffusion_policy`, then build a `DiffControlPolicy` from it with `from_base` and train only
the copy (`trainable_parameters` holds nothing else, and the base's `requires_grad` is off).

At an episode's first step there is no previous window yet: the first window then comes from
the base policy alone, as in the original implementation (`sample(prev_action=None)`).
"""

from __future__ import annotations

import torch

from policy.config import PolicyConfig
from policy.controlnet import ControlNet1D
from policy.diffusion_policy import DiffusionPolicy
from policy.unet import ControlResiduals


class DiffControlPolicy(DiffusionPolicy):
    """Base diffusion policy + transition model; see the module docstring."""

    uses_history = True

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.transition = ControlNet1D(self.unet, config.action_dim)
        self.freeze_base()

    @classmethod
    def from_base(cls, base: DiffusionPolicy) -> DiffControlPolicy:
        """Diff-Control for a trained base: its weights, statistics and a fresh copy of them.

        The result predicts exactly the base's noise until the transition model is trained.
        """
        cfg = PolicyConfig.from_dict({**base.config.to_dict(), "method": "diff_control"})
        policy = cls(cfg)
        missing, unexpected = policy.load_state_dict(base.state_dict(), strict=False)
        assert not unexpected and all(k.startswith("transition.") for k in missing)
        policy.transition.copy_from_base(policy.unet)
        policy.freeze_base()
        return policy

    def freeze_base(self) -> None:
        """requires_grad off for everything but the transition model."""
        for name, param in self.named_parameters():
            param.requires_grad_(name.startswith("transition."))

    def base_parameters(self) -> list[torch.nn.Parameter]:
        return [p for n, p in self.named_parameters() if not n.startswith("transition.")]

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        return list(self.transition.parameters())

    def control(
        self,
        sample: torch.Tensor,
        cond: torch.Tensor,
        prev_norm: torch.Tensor | None,
    ) -> ControlResiduals | None:
        if prev_norm is None:
            return None
        return self.transition(sample, prev_norm, cond)
