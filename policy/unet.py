"""The 1-D temporal conditional U-Net that denoises an action window.

After Janner et al. (Diffuser) and Chi et al. (Diffusion Policy): residual blocks of Conv1d,
GroupNorm and Mish over the time axis of the window, conditioned by FiLM (a per-channel scale
and bias) on a global vector made of the diffusion-step embedding and the observation
features. The down path halves the window at every level but the last, the up path doubles it
back and concatenates the skip connection of the same level.

`forward` accepts `ControlResiduals`, the features Diff-Control's transition model adds to
every skip connection and to the middle block's output (see `policy/controlnet.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from policy.errors import ConfigError


@dataclass
class UNetOptions:
    """Shape of the U-Net.

    Attributes:
        down_dims: channels of each level of the down path; len(down_dims) - 1 halvings, so the
            window must be divisible by 2 ** (len(down_dims) - 1).
        kernel_size: temporal convolution width (odd).
        n_groups: GroupNorm groups; every entry of down_dims must be divisible by it.
        step_embed_dim: size of the sinusoidal diffusion-step embedding.
        film_scale: FiLM with scale and bias (Diffusion Policy); False gives the bias-only
            conditioning of the original Diff-Control code.
    """

    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    film_scale: bool = True

    def __post_init__(self) -> None:
        self.down_dims = tuple(int(d) for d in self.down_dims)
        if len(self.down_dims) < 1:
            raise ConfigError("`down_dims` needs at least one level. Got down_dims=().")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ConfigError(
                f"`kernel_size` should be odd and positive. Got kernel_size={self.kernel_size}."
            )
        for d in self.down_dims:
            if d < 1 or d % self.n_groups:
                raise ConfigError(
                    f"Every entry of `down_dims` should be a positive multiple of n_groups="
                    f"{self.n_groups} (GroupNorm). Got down_dims={self.down_dims}."
                )
        if self.step_embed_dim < 2 or self.step_embed_dim % 2:
            raise ConfigError(
                f"`step_embed_dim` should be even. Got step_embed_dim={self.step_embed_dim}."
            )

    def check_window(self, window: int) -> None:
        factor = 2 ** (len(self.down_dims) - 1)
        if window % factor:
            raise ConfigError(
                f"The window should be an integer multiple of the U-Net's downsampling factor "
                f"{factor} ({len(self.down_dims)} levels). Got window={window}."
            )


@dataclass
class ControlResiduals:
    """Features added to the base U-Net: one per down level (B, C_i, W / 2**i) and the middle
    block's output (B, C_last, W / 2**(L-1))."""

    skips: list[torch.Tensor]
    mid: torch.Tensor


class SinusoidalStepEmbedding(nn.Module):
    """Diffusion step k (B,) -> (B, dim) sinusoidal features."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=k.device) / (half - 1 or 1))
        arg = k.float()[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, keeping the length."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM from the global condition between them, plus a residual.

    x: (B, c_in, T), cond: (B, cond_dim) -> (B, c_out, T).
    """

    def __init__(
        self,
        c_in: int,
        c_out: int,
        cond_dim: int,
        kernel_size: int,
        n_groups: int,
        film_scale: bool,
    ) -> None:
        super().__init__()
        self.film_scale = film_scale
        self.c_out = c_out
        self.conv1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, c_out * (2 if film_scale else 1)))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.conv1(x)
        film = self.film(cond)[:, :, None]
        if self.film_scale:
            scale, bias = film[:, : self.c_out], film[:, self.c_out :]
            out = scale * out + bias
        else:
            out = out + film
        out = self.conv2(out)
        return out + self.residual(x)


class DownLevel(nn.Module):
    """Two residual blocks, then (except at the last level) a stride-2 convolution."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, opts: UNetOptions, last: bool) -> None:
        super().__init__()
        args = (cond_dim, opts.kernel_size, opts.n_groups, opts.film_scale)
        self.res1 = ConditionalResidualBlock1D(c_in, c_out, *args)
        self.res2 = ConditionalResidualBlock1D(c_out, c_out, *args)
        self.down = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (skip at this level's length, input of the next level)."""
        skip = self.res2(self.res1(x, cond), cond)
        return skip, self.down(skip)


class MidBlock(nn.Module):
    def __init__(self, c: int, cond_dim: int, opts: UNetOptions) -> None:
        super().__init__()
        args = (cond_dim, opts.kernel_size, opts.n_groups, opts.film_scale)
        self.res1 = ConditionalResidualBlock1D(c, c, *args)
        self.res2 = ConditionalResidualBlock1D(c, c, *args)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.res2(self.res1(x, cond), cond)


class ConditionalUnet1D(nn.Module):
    """Noise prediction eps(a_k, k | obs) for a window of actions.

    Args:
        action_dim: A, channels of the window.
        obs_dim: size of the observation feature vector that joins the step embedding.
        opts: widths, kernel, groups.
    """

    def __init__(self, action_dim: int, obs_dim: int, opts: UNetOptions) -> None:
        super().__init__()
        self.opts = opts
        dims = opts.down_dims
        d_step = opts.step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(d_step),
            nn.Linear(d_step, 4 * d_step),
            nn.Mish(),
            nn.Linear(4 * d_step, d_step),
        )
        cond_dim = d_step + obs_dim
        self.cond_dim = cond_dim
        ins = (action_dim, *dims[:-1])
        self.down = nn.ModuleList(
            DownLevel(c_in, c_out, cond_dim, opts, last=i == len(dims) - 1)
            for i, (c_in, c_out) in enumerate(zip(ins, dims, strict=True))
        )
        self.mid = MidBlock(dims[-1], cond_dim, opts)
        args = (cond_dim, opts.kernel_size, opts.n_groups, opts.film_scale)
        self.up = nn.ModuleList()
        for i in reversed(range(len(dims))):
            c_out = dims[i - 1] if i > 0 else dims[0]
            self.up.append(
                nn.ModuleDict(
                    {
                        "res1": ConditionalResidualBlock1D(2 * dims[i], c_out, *args),
                        "res2": ConditionalResidualBlock1D(c_out, c_out, *args),
                        "up": nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1)
                        if i > 0
                        else nn.Identity(),
                    }
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(dims[0], dims[0], opts.kernel_size, opts.n_groups),
            nn.Conv1d(dims[0], action_dim, 1),
        )

    def condition(self, timestep: torch.Tensor, obs_feature: torch.Tensor) -> torch.Tensor:
        """(B,) diffusion steps and (B, obs_dim) features -> (B, cond_dim) FiLM input."""
        return torch.cat([self.step_encoder(timestep), obs_feature], dim=-1)

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        obs_feature: torch.Tensor,
        control: ControlResiduals | None = None,
        cond: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """sample: (B, W, A) noisy window; timestep: (B,); obs_feature: (B, obs_dim);
        cond: the FiLM vector `condition(timestep, obs_feature)` if the caller already has it.

        Returns the predicted noise, (B, W, A).
        """
        if cond is None:
            cond = self.condition(timestep, obs_feature)
        x = sample.transpose(1, 2)
        skips = []
        for level in self.down:
            skip, x = level(x, cond)
            skips.append(skip)
        x = self.mid(x, cond)
        if control is not None:
            skips = [s + c for s, c in zip(skips, control.skips, strict=True)]
            x = x + control.mid
        for block in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = block["res2"](block["res1"](x, cond), cond)
            x = block["up"](x)
        return self.final(x).transpose(1, 2)
