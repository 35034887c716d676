"""BC-Z LSTM: Image-BC plus an LSTM over the previous action window.

The Diff-Control paper's history-aware regression baseline. The previous window
a_[W_{t-h}] (normalised) is read by an LSTM step by step; its final hidden state joins the
language embedding in the condition vector, which drives the ResNet's FiLM layers and is
concatenated to the head's input. Everything else is `policy.image_bc`.

At an episode's start there is no previous window (`prev_action=None`). The policy then uses
a learned "no history" vector in place of the LSTM's state. It is trained by replacing the
history of a random `history_dropout` fraction of each batch with it, so the first window
of an episode is as trained as the others, and an all-zero window (which is a real, mid-range
window in normalised units) is never mistaken for "no history".
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from policy.config import PolicyConfig
from policy.errors import ConfigError
from policy.image_bc import ImageBCOptions, ImageBCPolicy, _fraction, _positive_int


@dataclass
class BCZLSTMOptions(ImageBCOptions):
    """Settings of BC-Z LSTM: those of `ImageBCOptions` plus the history encoder.

    Attributes:
        lstm_hidden: size of the LSTM's hidden state, the history feature.
        lstm_layers: stacked LSTM layers.
        history_dropout: fraction of training samples whose history is replaced by the
            learned "no history" vector (teaches the first window of an episode; 0 never).
    """

    lstm_hidden: int = 128
    lstm_layers: int = 1
    history_dropout: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive_int(self, "lstm_hidden")
        _positive_int(self, "lstm_layers")
        _fraction(self, "history_dropout")


class BCZLSTMPolicy(ImageBCPolicy):
    """BC-Z with an LSTM over the previous window merged into the conditioning."""

    uses_history = True
    options_class = BCZLSTMOptions

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        opts: BCZLSTMOptions = self.options
        self.history = nn.LSTM(
            config.action_dim, opts.lstm_hidden, num_layers=opts.lstm_layers, batch_first=True
        )
        self.no_history = nn.Parameter(torch.zeros(opts.lstm_hidden))

    def _condition_dim(self) -> int:
        # Called by the parent's __init__, after it has parsed the options.
        return (self.config.lang_dim or 0) + self.options.lstm_hidden

    def encode_history(self, prev_action: torch.Tensor | None, batch_size: int) -> torch.Tensor:
        """History feature.

        Args:
            prev_action: (B, W, A) raw units, or None at an episode's start.

        Returns:
            (B, lstm_hidden): the LSTM's final hidden state (top layer), or the learned
            "no history" vector for every row when prev_action is None.
        """
        if prev_action is None:
            return self.no_history.unsqueeze(0).expand(batch_size, -1)
        self.check_prev_action(prev_action, batch_size)
        if not torch.isfinite(prev_action).all():
            raise ConfigError("'prev_action' contains NaN or infinite values.")
        _, (hidden, _) = self.history(self.action_normalizer.normalize(prev_action.float()))
        feature = hidden[-1]
        if self.training:
            # Always through torch.where, so the "no history" vector is in every step's
            # graph (DistributedDataParallel expects every parameter used).
            rate = self.options.history_dropout
            drop = torch.rand(batch_size, 1, device=feature.device) < rate
            feature = torch.where(drop, self.no_history.expand_as(feature), feature)
        return feature

    def _condition(
        self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor | None, batch_size: int
    ) -> torch.Tensor:
        parts = [self.encode_history(prev_action, batch_size)]
        if self.config.lang_dim is not None:
            parts.insert(0, obs["lang"].float())
        return torch.cat(parts, dim=-1)
