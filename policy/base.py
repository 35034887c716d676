"""The surface every method shares: a loss for a batch, windows for an observation.

Tensors crossing this interface (B = batch, W = window, A = action_dim, S = state_dim):

- ``batch["action"]``: (B, W, A) float, raw units: the window a_[W_t] to predict.
- ``batch["prev_action"]``: (B, W, A) float, raw units: the window a_[W_{t-h}] generated h
  steps earlier (only methods with history read it).
- ``batch["state"]``: (B, S) float, raw units: the low-dimensional observation.
- ``batch["image"]``: (B, 3, H, H) float in [0, 1]: the camera frame, if the config has one.
  A training batch may carry ``batch["image_feature"]`` (B, F) instead: the frame already
  through this policy's own frozen image encoder (`WindowDataset.cache_image_features`).
- ``batch["lang"]``: (B, L) float: the frozen sentence embedding, if the config has one.
- ``batch["target_pos"]``, ``batch["ee_pos"]``: (B, 3) float, auxiliary labels that ModAttn
  supervises (optional for every other method).

Observations passed to `sample` use the same keys without "action"/"prev_action".
Actions in and out are in raw units; normalisation to [-1, 1] happens inside the policy.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable

import torch
from torch import nn

from policy.config import PolicyConfig
from policy.errors import ConfigError
from policy.normalizer import MinMaxNormalizer


class Policy(nn.Module, ABC):
    """Base class of every method.

    Subclasses implement `compute_loss` and `sample`. `forward(batch)` is the loss, so a
    policy can be wrapped in DistributedDataParallel as it is.
    """

    #: True for methods that read ``prev_action`` (Diff-Control, BC-Z LSTM).
    uses_history: bool = False
    #: True for methods whose samples differ from call to call (the diffusion methods).
    stochastic: bool = False

    # ---- hooks the app reads through `policy.registry.MethodSpec` ---------------------
    # A method that stores, loads, trains or samples fast like the others declares nothing;
    # one that does not (BID) overrides these in its own file, so no caller names it.

    #: The method whose checkpoint folder (`<task>/<name>/`) this one reads; None: its own.
    checkpoint_method: str | None = None
    #: None if `diffcontrol train` trains it, else the one-line reason it cannot.
    not_trainable: str | None = None

    @classmethod
    def load(cls, path, method: str, task: str | None = None, device="cpu") -> Policy:
        """The policy stored in checkpoint directory `path` (checked to hold `method` for
        `task`). Raises policy.errors.CheckpointError with the reason when it cannot."""
        from policy.checkpoint import load_checkpoint

        return load_checkpoint(path, method=method, task=task, device=device)

    @classmethod
    def checkpoint_identity(cls, path) -> tuple[dict, str]:
        """What, besides the checkpoint in `path` itself, decides this method's windows:
        (entries for a results record, a string appended to its cache key). Default: nothing."""
        return {}, ""

    def fast_sampler(self, make_fast):
        """A sampler with this policy's `sample` contract built with `make_fast(policy)` (the
        fast path of `policy.fast`), or None for the default: `make_fast(self)`."""
        return None

    def shared_copy(self) -> Policy:
        """A policy for a second caller: the same weights, none of this one's per-call state.
        Default: itself (a method whose `sample` keeps state, like BID's `last_decision`,
        returns a new object around the same networks)."""
        return self

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.action_normalizer = MinMaxNormalizer(config.action_dim)
        self.state_normalizer = MinMaxNormalizer(max(config.state_dim, 1))

    # ---- statistics -------------------------------------------------------------------
    def fit_normalizers(self, actions, states=None) -> None:
        """Set min-max statistics from the training data: actions (N, A), states (N, S)."""
        self.action_normalizer.fit(actions)
        if self.config.state_dim > 0:
            if states is None:
                raise ConfigError("This policy observes a state; pass the states to fit on.")
            self.state_normalizer.fit(states)

    def normalizer_stats(self) -> dict[str, dict[str, list[float]]]:
        stats = {"action": self.action_normalizer.stats()}
        if self.config.state_dim > 0:
            stats["state"] = self.state_normalizer.stats()
        return stats

    def load_normalizer_stats(self, stats: dict[str, dict[str, list[float]]]) -> None:
        self.action_normalizer.set_stats(stats["action"]["min"], stats["action"]["max"])
        if self.config.state_dim > 0:
            self.state_normalizer.set_stats(stats["state"]["min"], stats["state"]["max"])

    def normalize_position(self, xyz: torch.Tensor) -> torch.Tensor:
        """(B, 3) metres -> normalised with the action's x, y, z statistics (the actions are
        end-effector positions in the same world frame), for auxiliary position losses."""
        return self.action_normalizer.normalize(self._pad_position(xyz))[:, :3]

    def unnormalize_position(self, xyz: torch.Tensor) -> torch.Tensor:
        return self.action_normalizer.unnormalize(self._pad_position(xyz))[:, :3]

    def _pad_position(self, xyz: torch.Tensor) -> torch.Tensor:
        """(B, 3) -> (B, A), so the action normaliser can be used on positions."""
        rest = xyz.new_zeros(xyz.shape[0], self.config.action_dim - 3)
        return torch.cat([xyz, rest], dim=-1)

    def position_labels(self, batch: dict[str, torch.Tensor], key: str, batch_size: int):
        """``batch[key]`` (B, 3) metres, checked and normalised (`normalize_position`); None
        when the batch has no such labels."""
        if key not in batch:
            return None
        value = batch[key]
        if tuple(value.shape) != (batch_size, 3):
            raise ConfigError(
                f"{key!r} should have shape ({batch_size}, 3). Got {tuple(value.shape)}."
            )
        if not torch.isfinite(value).all():
            raise ConfigError(f"{key!r} contains NaN or infinite values.")
        return self.normalize_position(value.float())

    # ---- the surface ------------------------------------------------------------------
    @abstractmethod
    def compute_loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Scalar training loss for a batch (see the module docstring for the keys)."""

    @abstractmethod
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        num_samples: int = 1,
        prev_action: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Windows for a batch of observations.

        Args:
            obs: observation tensors with batch size B.
            num_samples: N windows per observation (deterministic methods repeat theirs).
            prev_action: (B, W, A) raw units, the previous window; None at an episode's start.
            generator: makes sampling reproducible.

        Returns:
            (B, N, W, A) actions in raw units.
        """

    def trainable_parameters(self) -> Iterable[nn.Parameter]:
        """The parameters the optimiser holds (Diff-Control's stage two: only the copy)."""
        return [p for p in self.parameters() if p.requires_grad]

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.compute_loss(batch)

    # ---- helpers for subclasses ------------------------------------------------------
    def check_batch(self, batch: dict[str, torch.Tensor], need_action: bool) -> int:
        """Validate shapes against the config; return the batch size B."""
        cfg = self.config
        sizes = []
        if need_action:
            sizes.append(_expect(batch, "action", (cfg.window, cfg.action_dim)))
            if self.uses_history:
                sizes.append(_expect(batch, "prev_action", (cfg.window, cfg.action_dim)))
        if cfg.state_dim > 0:
            sizes.append(_expect(batch, "state", (cfg.state_dim,)))
        if cfg.image_size is not None and "image_feature" in batch:
            sizes.append(_expect(batch, "image_feature", (cfg.image_features,)))
        elif cfg.image_size is not None:
            sizes.append(_expect(batch, "image", (3, cfg.image_size, cfg.image_size)))
        if cfg.lang_dim is not None:
            sizes.append(_expect(batch, "lang", (cfg.lang_dim,)))
        if len(set(sizes)) > 1:
            raise ConfigError(f"Batch entries disagree on the batch size: {sorted(set(sizes))}.")
        return sizes[0]

    def check_prev_action(self, prev_action: torch.Tensor, batch_size: int) -> None:
        cfg = self.config
        want = (batch_size, cfg.window, cfg.action_dim)
        if tuple(prev_action.shape) != want:
            raise ConfigError(
                f"prev_action should have shape {want} (B, W, A). Got {tuple(prev_action.shape)}."
            )


def _expect(batch: dict[str, torch.Tensor], key: str, tail: tuple[int, ...]) -> int:
    if key not in batch:
        raise ConfigError(
            f"The batch has no {key!r}; it has {', '.join(sorted(batch)) or 'nothing'}."
        )
    shape = tuple(batch[key].shape)
    if len(shape) != len(tail) + 1 or shape[1:] != tail:
        raise ConfigError(
            f"{key!r} should have shape (B, {', '.join(map(str, tail))}). Got {shape}."
        )
    if not all_finite(batch[key]):
        raise ConfigError(f"{key!r} contains NaN or infinite values.")
    return shape[0]


def all_finite(x: torch.Tensor) -> bool:
    """Whether `x` has no NaN or infinity. Its sum is finite when every entry is (a NaN or
    infinity carries through the sum), which costs a fraction of an elementwise test; only a
    sum that overflows or is not finite is checked entry by entry."""
    if not x.is_floating_point():
        return True
    return math.isfinite(x.sum().item()) or bool(torch.isfinite(x).all())
