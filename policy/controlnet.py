"""Diff-Control's transition model: a ControlNet over the base U-Net.

A trainable copy of the base U-Net's down path and middle block reads the previous action
window a_[W_{t-h}] and hands features back to the frozen base. Everything that crosses from the
copy into the base goes through a zero-initialised 1x1 convolution (`zero_conv`), and the
previous window enters the copy through a small encoder that ends in one, so a freshly built
Diff-Control predicts exactly the base's noise. Training then moves the copy away from zero
only as far as the previous window helps: a learned transition p(a_[W_t] | a_[W_{t-h}]) in
action space, the prediction step of a recursive Bayesian filter whose update is the base's
observation conditioning.

Aligned previous window (`DiffControlOptions.align_previous`, this project's addition; see
docs/baselines.md): the previous window covers [t - h, t - h + W) and the window being denoised
[t, t + W), so the actions they share sit h steps apart in the two tensors. With the option on,
the encoder reads the previous window twice, as it is and moved h steps earlier (its last action
held for the h steps it does not reach), so the shared actions line up in time with the ones
they should become, at every level of the copy.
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


class AlignedPrevious(nn.Module):
    """(B, A, W) previous window -> (B, 2A, W): the window, and beside it the same window moved
    `shift` steps earlier, its last action repeated over the `shift` steps it does not reach."""

    def __init__(self, shift: int) -> None:
        super().__init__()
        self.shift = int(shift)

    def forward(self, prev: torch.Tensor) -> torch.Tensor:
        held = prev[:, :, -1:].expand(-1, -1, self.shift)
        moved = torch.cat([prev[:, :, self.shift :], held], dim=2)
        return torch.cat([prev, moved], dim=1)


class ControlNet1D(nn.Module):
    """The trainable copy. Built from a base U-Net, whose weights it starts from.

    Args:
        base: the base U-Net; its down path and middle block are deep-copied.
        action_dim: A.
        align_shift: 0 to read the previous window as it is (the paper); h to read it also
            moved h steps earlier (`AlignedPrevious`), 0 < h < W.
    """

    def __init__(self, base: ConditionalUnet1D, action_dim: int, align_shift: int = 0) -> None:
        super().__init__()
        opts = base.opts
        dims = opts.down_dims
        self.down = copy.deepcopy(base.down)
        self.mid = copy.deepcopy(base.mid)
        # The previous window enters the copy's input; the last layer is a zero conv, so at
        # initialisation the copy sees exactly the base's input.
        layers = [
            Conv1dBlock(
                action_dim * (2 if align_shift else 1), dims[0], opts.kernel_size, opts.n_groups
            ),
            zero_conv(dims[0], action_dim),
        ]
        if align_shift:
            layers.insert(0, AlignedPrevious(align_shift))
        self.prev_encoder = nn.Sequential(*layers)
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
