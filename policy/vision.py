"""The image encoder: a ResNet-18 layout with GroupNorm, trained from scratch.

Diff-Control's original code (and Diffusion Policy's) encodes one camera frame with a
ResNet-18 whose BatchNorm layers are replaced by GroupNorm, because BatchNorm's running
statistics interact badly with EMA weights and small batches. This module keeps that layout
(a 7x7 stride-2 stem and a max-pool, then 4 stages of 2 BasicBlocks, the last three stages
halving the resolution, widths ``width * (1, 2, 4, 8)``) and makes the width configurable so
that training fits on a CPU (``width=64`` is torchvision's ResNet-18).

BC-Z conditions the same kind of network on language with FiLM: every residual block's
output is scaled and shifted per channel by values computed from a conditioning vector.
Pass ``film_dim`` to build those layers and give ``film=(B, film_dim)`` to `forward`.

Spatial resolution after each stage, for a side H input: H/4, H/8, H/16, H/32
(96 -> 24, 12, 6, 3; 224 -> 56, 28, 14, 7).
"""

from __future__ import annotations

import torch
from torch import nn

from policy.errors import ConfigError


def _groups(channels: int) -> int:
    """GroupNorm groups: 8 as in Diffusion Policy's encoder, fewer if 8 does not divide."""
    for groups in (8, 4, 2, 1):
        if channels % groups == 0:
            return groups
    return 1


class BasicBlock(nn.Module):
    """ResNet BasicBlock (two 3x3 convs) with GroupNorm and optional FiLM before the sum.

    Args:
        in_channels, out_channels: channels of the input and output maps.
        stride: 2 halves the resolution (the first block of stages 2-4).
        film_dim: size of the FiLM conditioning vector; None for no FiLM.
    """

    def __init__(
        self, in_channels: int, out_channels: int, stride: int = 1, film_dim: int | None = None
    ) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(_groups(out_channels), out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(_groups(out_channels), out_channels)
        self.act = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                nn.GroupNorm(_groups(out_channels), out_channels),
            )
        self.film: nn.Linear | None = None
        if film_dim is not None:
            self.film = nn.Linear(film_dim, 2 * out_channels)
            # Zero init: the block starts as a plain ResNet block (scale 1, shift 0), so
            # language can only help once it has learned to.
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

    def forward(self, x: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, C_in, H, W), film: (B, film_dim) or None -> (B, C_out, H', W')."""
        out = self.act(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        if self.film is not None and film is not None:
            gamma, beta = self.film(film).chunk(2, dim=-1)
            out = out * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
        return self.act(out + self.shortcut(x))


class ResNet18GN(nn.Module):
    """ResNet-18 layout with GroupNorm, from scratch, for one RGB frame.

    Args:
        in_channels: image channels (3 for RGB).
        width: channels of the first stage; stages have width * (1, 2, 4, 8) (64 is the
            original ResNet-18, 32 is this project's CPU default).
        out_dim: size of the vector `forward` returns (global average pool, then a Linear);
            None returns the pooled features themselves (`feature_channels` values).
        film_dim: size of the FiLM conditioning vector (BC-Z's language); None for no FiLM.
        stages: how many of the 4 stages to build (4 is ResNet-18; fewer keeps a finer
            feature map, e.g. 3 gives H/16 tokens for attention).

    Input images are (B, in_channels, H, W) float in [0, 1]; they are mapped to [-1, 1]
    inside. Any H, W >= 32 works (96 and 224 are the sizes used here).
    """

    def __init__(
        self,
        in_channels: int = 3,
        width: int = 32,
        out_dim: int | None = 256,
        film_dim: int | None = None,
        stages: int = 4,
    ) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("width", width)):
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"`{name}` should be a positive integer. Got {name}={value!r}.")
        if out_dim is not None and (not isinstance(out_dim, int) or out_dim < 1):
            raise ConfigError(f"`out_dim` should be a positive integer or None. Got {out_dim!r}.")
        if film_dim is not None and (not isinstance(film_dim, int) or film_dim < 1):
            raise ConfigError(f"`film_dim` should be a positive integer or None. Got {film_dim!r}.")
        if stages not in (1, 2, 3, 4):
            raise ConfigError(f"`stages` should be 1, 2, 3 or 4. Got stages={stages!r}.")
        self.in_channels = in_channels
        self.width = width
        self.film_dim = film_dim
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 7, 2, 3, bias=False),
            nn.GroupNorm(_groups(width), width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        blocks = []
        channels = width
        for stage in range(stages):
            out_channels = width * 2**stage
            stride = 1 if stage == 0 else 2
            blocks.append(BasicBlock(channels, out_channels, stride, film_dim))
            blocks.append(BasicBlock(out_channels, out_channels, 1, film_dim))
            channels = out_channels
        self.blocks = nn.ModuleList(blocks)
        #: C, channels of the map `spatial_features` returns.
        self.feature_channels = channels
        self.downsampling = 4 * 2 ** (stages - 1)
        self.proj: nn.Module = nn.Identity() if out_dim is None else nn.Linear(channels, out_dim)
        #: size of the vector `forward` returns.
        self.out_dim = channels if out_dim is None else out_dim

    def feature_size(self, image_size: int) -> int:
        """Side h of the feature map for a square input of side `image_size`."""
        size = (image_size + 1) // 2  # stem conv, stride 2, padding 3
        size = (size + 1) // 2  # max-pool, stride 2, padding 1
        for _ in range(len(self.blocks) // 2 - 1):
            size = (size + 1) // 2
        return size

    def spatial_features(self, x: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """The last stage's feature map, for attention over image tokens.

        Args:
            x: (B, in_channels, H, W) float in [0, 1].
            film: (B, film_dim) conditioning vector, or None (no modulation).

        Returns:
            (B, C, h, w) with C = `feature_channels` and h = `feature_size(H)`.
        """
        self._check(x, film)
        out = self.stem(x * 2.0 - 1.0)
        for block in self.blocks:
            out = block(out, film)
        return out

    def forward(self, x: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """(B, in_channels, H, W) in [0, 1] (and film (B, film_dim)) -> (B, out_dim)."""
        return self.proj(self.spatial_features(x, film).mean(dim=(2, 3)))

    def _check(self, x: torch.Tensor, film: torch.Tensor | None) -> None:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ConfigError(
                f"Images should have shape (B, {self.in_channels}, H, W). Got {tuple(x.shape)}."
            )
        if not x.is_floating_point():
            raise ConfigError(
                f"Images should be float in [0, 1]; got dtype {x.dtype} (divide uint8 by 255)."
            )
        # A frame in 0..255 would train and run, silently wrong: refuse it.
        if x.numel() and float(x.detach().amax()) > 1.5:
            raise ConfigError("Images should be float in [0, 1]; these look like 0..255.")
        if min(x.shape[2:]) < 32:
            raise ConfigError(f"Images should be at least 32 x 32. Got {tuple(x.shape[2:])}.")
        if film is not None:
            if self.film_dim is None:
                raise ConfigError("This encoder was built without FiLM (film_dim=None).")
            if tuple(film.shape) != (x.shape[0], self.film_dim):
                raise ConfigError(
                    f"The FiLM vector should have shape ({x.shape[0]}, {self.film_dim}). "
                    f"Got {tuple(film.shape)}."
                )
