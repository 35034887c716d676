"""Image-BC, the BC-Z baseline (Jang et al., CoRL 2021): regress the action window directly.

A FiLM-conditioned ResNet encodes the camera frame, the language embedding driving the FiLM
layers of every residual block; the normalised end-effector pose is concatenated to the
pooled image features and an MLP head regresses the whole normalised window (W x A) with a
Huber loss. It is deterministic and stateless: one window per observation, whatever came
before.

Without a camera (the cosine toy) the vision branch is dropped and the head sees the state
and the language embedding only, so the method can join every table.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from policy.base import Policy
from policy.config import PolicyConfig, options_from_dict
from policy.errors import ConfigError
from policy.vision import ResNet18GN


@dataclass
class ImageBCOptions:
    """Settings of Image-BC (`PolicyConfig.method_options`).

    Attributes:
        image_dim: size of the pooled image feature after the ResNet's final Linear.
        film: True lets the condition (language) drive FiLM in every residual block, as in
            BC-Z; False only concatenates it to the head's input.
        film_dim: the condition is first projected to this size, then each block's FiLM
            layer maps it to a per-channel scale and shift (keeps the FiLM layers small).
        hidden_dim: width of the MLP head's hidden layers.
        head_layers: number of hidden layers of the head (BC-Z used two).
        dropout: dropout before each hidden layer of the head.
        huber_delta: Huber loss threshold in normalised action units ([-1, 1]): errors below
            it are squared, larger ones linear, so rare outlier demonstrations pull less.
    """

    image_dim: int = 256
    film: bool = True
    film_dim: int = 128
    hidden_dim: int = 256
    head_layers: int = 2
    dropout: float = 0.0
    huber_delta: float = 0.1

    def __post_init__(self) -> None:
        for name in ("image_dim", "film_dim", "hidden_dim", "head_layers"):
            _positive_int(self, name)
        if not isinstance(self.film, bool):
            raise ConfigError(f"`film` should be true or false. Got film={self.film!r}.")
        _fraction(self, "dropout")
        if not self.huber_delta > 0:
            raise ConfigError(
                f"`huber_delta` should be > 0 (normalised units). Got huber_delta={self.huber_delta!r}."
            )


class ImageBCPolicy(Policy):
    """BC-Z: FiLM ResNet on the image, language as FiLM, MLP head to the whole window."""

    options_class: type[ImageBCOptions] = ImageBCOptions

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.options = options_from_dict(self.options_class, config.method_options, config.method)
        opts = self.options
        cond_dim = self._condition_dim()
        self.uses_vision = config.image_size is not None
        film_input = cond_dim if (self.uses_vision and opts.film and cond_dim > 0) else 0

        self.film_proj: nn.Module | None = None
        self.vision: ResNet18GN | None = None
        if self.uses_vision:
            if film_input:
                self.film_proj = nn.Sequential(nn.Linear(film_input, opts.film_dim), nn.ReLU())
            self.vision = ResNet18GN(
                width=config.vision_width,
                out_dim=opts.image_dim,
                film_dim=opts.film_dim if film_input else None,
            )
        head_in = (opts.image_dim if self.uses_vision else 0) + config.state_dim + cond_dim
        self.head = _mlp(
            head_in,
            opts.hidden_dim,
            config.window * config.action_dim,
            opts.head_layers,
            opts.dropout,
        )

    # ---- conditioning (BC-Z LSTM extends these) -------------------------------------
    def _condition_dim(self) -> int:
        """Size of the condition vector: the language embedding (0 without one)."""
        return self.config.lang_dim or 0

    def _condition(
        self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor | None, batch_size: int
    ) -> torch.Tensor | None:
        """(B, cond_dim) condition that drives FiLM and joins the head's input, or None."""
        if self.config.lang_dim is None:
            return None
        return obs["lang"].float()

    # ---- the network ----------------------------------------------------------------
    def predict_window(
        self, obs: dict[str, torch.Tensor], prev_action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The regressed window in normalised units.

        Args:
            obs: `state` (B, S), `image` (B, 3, H, H) in [0, 1], `lang` (B, L) as configured.
            prev_action: (B, W, A) raw units (read only by methods with history).

        Returns:
            (B, W, A), not clipped.
        """
        batch_size = self.check_batch(obs, need_action=False)
        cond = self._condition(obs, prev_action, batch_size)
        parts = []
        if self.vision is not None:
            film = self.film_proj(cond) if self.film_proj is not None else None
            parts.append(self.vision(obs["image"].float(), film))
        if self.config.state_dim > 0:
            parts.append(self.state_normalizer.normalize(obs["state"].float()))
        if cond is not None:
            parts.append(cond)
        out = self.head(torch.cat(parts, dim=-1))
        return out.view(batch_size, self.config.window, self.config.action_dim)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Huber loss between the regressed and the demonstrated window (normalised)."""
        self.check_batch(batch, need_action=True)
        target = self.action_normalizer.normalize(batch["action"].float())
        pred = self.predict_window(batch, batch.get("prev_action"))
        return F.huber_loss(pred, target, delta=self.options.huber_delta)

    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, N, W, A) raw units: the one regressed window, repeated N times.

        `generator` is ignored (the method is deterministic); `prev_action` is ignored by
        Image-BC and read by BC-Z LSTM.
        """
        return repeat_window(self, self.predict_window(obs, prev_action), num_samples)


def repeat_window(policy: Policy, window: torch.Tensor, num_samples: int) -> torch.Tensor:
    """Normalised (B, W, A) -> raw (B, N, W, A): clip to [-1, 1], unnormalise, repeat N times.

    Clipping keeps a regressed action inside the range seen in the demonstrations.
    """
    if not isinstance(num_samples, int) or num_samples < 1:
        raise ConfigError(f"`num_samples` should be a positive integer. Got {num_samples!r}.")
    raw = policy.action_normalizer.unnormalize(window.clamp(-1.0, 1.0))
    return raw.unsqueeze(1).expand(-1, num_samples, -1, -1).contiguous()


def _mlp(in_dim: int, hidden: int, out_dim: int, layers: int, dropout: float) -> nn.Sequential:
    """`layers` hidden Linear+ReLU layers (with dropout), then a Linear to `out_dim`."""
    modules: list[nn.Module] = []
    dim = in_dim
    for _ in range(layers):
        if dropout > 0:
            modules.append(nn.Dropout(dropout))
        modules += [nn.Linear(dim, hidden), nn.ReLU()]
        dim = hidden
    modules.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*modules)


def _positive_int(options: object, name: str) -> None:
    value = getattr(options, name)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"`{name}` should be a positive integer. Got {name}={value!r}.")


def _fraction(options: object, name: str) -> None:
    value = getattr(options, name)
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
        raise ConfigError(f"`{name}` should be in [0, 1). Got {name}={value!r}.")
