"""Diff-Control's transition model: a ControlNet over the base U-Net.

A trainable copy of the base U-Net's down path and middle block reads the previous action
window a_[W_{t-h}] and hands features back to the frozen base. Everything that crosses from the
copy into the base goes through a zero-initialised 1x1 convolution (`zero_conv`), and the
previous window enters the copy through a small encoder that ends in one, so a freshly built
Diff-Control predicts exactly the base's noise. Training then moves the copy away from zero
only as far as the previous window helps: a learned transition p(a_[W_t] | a_[W_{t-h}]) in
action space, the prediction step of a recursive Bayesian filter whose update is the base's
observation conditioning.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from policy.unet import ConditionalUnet1D, ControlResiduals, Conv1dBlock


def zero_conv(channels_in: int, channels_out: int | None = None) -> nn.Conv1d:
    """A 1x1 convolution whose weights and bias start at exactly zero."""
    conv = nn.Conv1d(channels_in, channels_out or channels_in, 1)
    nn.init.zeros_(conv.weight)
    nn.init.zeros_(conv.bias)
    return conv


class ControlNet1D(nn.Module):
    """The trainable copy. Built from a base U-Net, whose weights it starts from.

    Args:
        base: the base U-Net; its down path and middle block are deep-copied.
        action_dim: A.
    """

    def __init__(self, base: ConditionalUnet1D, action_dim: int) -> None:
        super().__init__()
        opts = base.opts
        dims = opts.down_dims
        self.down = copy.deepcopy(base.down)
        self.mid = copy.deepcopy(base.mid)
        # The previous window enters the copy's input; the last layer is a zero conv, so at
        # initialisation the copy sees exactly the base's input.
        self.prev_encoder = nn.Sequential(
            Conv1dBlock(action_dim, dims[0], opts.kernel_size, opts.n_groups),
            zero_conv(dims[0], action_dim),
        )
        self.zero_skips = nn.ModuleList(zero_conv(d) for d in dims)
        self.zero_mid = zero_conv(dims[-1])

    def copy_from_base(self, base: ConditionalUnet1D) -> None:
        """Re-initialise the copy from (trained) base weights; zero convs are left as they are."""
        self.down.load_state_dict(base.down.state_dict())
        self.mid.load_state_dict(base.mid.state_dict())

    def forward(
        self, sample: torch.Tensor, prev_window: torch.Tensor, cond: torch.Tensor
    ) -> ControlResiduals:
        """sample: (B, W, A) noisy window; prev_window: (B, W, A) normalised previous window;
        cond: (B, cond_dim), the base's FiLM vector (step embedding + observation features).
        """
        x = sample.transpose(1, 2) + self.prev_encoder(prev_window.transpose(1, 2))
        skips = []
        for level, zero in zip(self.down, self.zero_skips, strict=True):
            skip, x = level(x, cond)
            skips.append(zero(skip))
        mid = self.zero_mid(self.mid(x, cond))
        return ControlResiduals(skips=skips, mid=mid)
