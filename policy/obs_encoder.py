"""Observation features for the diffusion methods: state, camera image and instruction.

The image goes through a ResNet-18-layout encoder with GroupNorm trained from scratch (as in
the original Diff-Control), the frozen sentence embedding through a linear projection, and the
normalised low-dimensional state is passed as it is. The concatenation joins the diffusion-step
embedding in the U-Net's FiLM vector.
"""

from __future__ import annotations

import torch
from torch import nn

from policy.config import PolicyConfig


class ObservationEncoder(nn.Module):
    """obs dict -> (B, out_dim) features.

    Args:
        config: which of state (B, S), image (B, 3, H, H) in [0, 1] and lang (B, L) exist.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.out_dim = config.state_dim
        self.vision = None
        self.lang = None
        if config.image_size is not None:
            from policy.vision import ResNet18GN

            self.vision = ResNet18GN(width=config.vision_width, out_dim=config.image_features)
            self.out_dim += config.image_features
        if config.lang_dim is not None:
            self.lang = nn.Linear(config.lang_dim, config.lang_features)
            self.out_dim += config.lang_features

    def image_part(self, feature: torch.Tensor) -> torch.Tensor:
        """The image part (B, image_features) of `forward`'s features (state comes first)."""
        start = self.config.state_dim
        return feature[:, start : start + self.config.image_features]

    def forward(
        self, obs: dict[str, torch.Tensor], state_norm: torch.Tensor | None
    ) -> torch.Tensor:
        """state_norm: (B, S) the already normalised state, or None when S = 0.

        ``obs["image_feature"]``, where present, stands for ``self.vision(obs["image"])``
        computed beforehand (a frozen encoder's features, cached for training).
        """
        parts = []
        if state_norm is not None:
            parts.append(state_norm)
        if self.vision is not None and "image_feature" in obs:
            parts.append(obs["image_feature"])
        elif self.vision is not None:
            parts.append(self.vision(obs["image"]))
        if self.lang is not None:
            parts.append(self.lang(obs["lang"]))
        return torch.cat(parts, dim=-1)
