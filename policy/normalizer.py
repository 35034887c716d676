"""Min-max normalisation to [-1, 1], with the statistics stored in the model.

Diffusion Policy normalises actions (and low-dimensional observations) to [-1, 1] so that the
diffusion's clipping range matches the data. Statistics are buffers, so they travel with the
weights and the JSON config.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from policy.errors import ConfigError

# A dimension whose range is smaller than this is treated as constant: it maps to 0, and back
# to its value, instead of blowing up a division.
_MIN_RANGE = 1e-6


class MinMaxNormalizer(nn.Module):
    """Maps x in [min, max] (per last-axis dimension) to [-1, 1] and back.

    Args:
        dim: size of the last axis.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.register_buffer("low", -torch.ones(dim))
        self.register_buffer("high", torch.ones(dim))

    def fit(self, data: np.ndarray | torch.Tensor) -> MinMaxNormalizer:
        """Set the statistics from data of shape (..., dim)."""
        x = torch.as_tensor(np.asarray(data, dtype=np.float32)).reshape(-1, self.dim)
        if x.shape[0] == 0:
            raise ConfigError("Cannot fit a normaliser on an empty array.")
        if not torch.isfinite(x).all():
            raise ConfigError("Cannot fit a normaliser on data with NaN or infinite values.")
        self.set_stats(x.min(0).values.tolist(), x.max(0).values.tolist())
        return self

    def set_stats(self, low: list[float], high: list[float]) -> None:
        if len(low) != self.dim or len(high) != self.dim:
            raise ConfigError(
                f"Normaliser statistics should have {self.dim} values. Got {len(low)} and {len(high)}."
            )
        self.low.copy_(torch.tensor(low, dtype=torch.float32))
        self.high.copy_(torch.tensor(high, dtype=torch.float32))

    def stats(self) -> dict[str, list[float]]:
        return {"min": self.low.tolist(), "max": self.high.tolist()}

    def _scale(self) -> tuple[torch.Tensor, torch.Tensor]:
        span = self.high - self.low
        constant = span < _MIN_RANGE
        half = torch.where(constant, torch.ones_like(span), span / 2)
        mid = (self.high + self.low) / 2
        return mid, half

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mid, half = self._scale()
        return (x - mid) / half

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        # The true half-range, so that a constant dimension maps back to its value whatever y.
        mid = (self.high + self.low) / 2
        return y * ((self.high - self.low) / 2) + mid
