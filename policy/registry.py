"""The methods: name -> policy class and the facts about it a caller needs.

This is the one list of methods of the policy layer. `policy.config.METHODS` holds the same
names (the config validates them without importing every network); the app's presentation
facts (labels, colours, the paper's numbers) are keyed by them in `app/catalogue.py`.

Adding a method: its file in `policy/` (a `Policy` subclass with an `options_class`
dataclass), one `MethodSpec` row below, its name in `policy.config.METHODS`, and its label
in `app/catalogue.py`. A method that does not store, load, train or sample fast like the
others overrides the hooks of `policy.base.Policy` in its own file (`checkpoint_method`,
`load`, `not_trainable`, `checkpoint_identity`, `fast_sampler`, `shared_copy`; BID does); the app reads
them through `MethodSpec` and never names a method.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from policy.base import Policy
from policy.bcz_lstm import BCZLSTMPolicy
from policy.bid import BidPolicy
from policy.config import METHODS, PolicyConfig
from policy.diff_control import DiffControlPolicy
from policy.diffusion_policy import DiffusionPolicy
from policy.errors import ConfigError
from policy.image_bc import ImageBCPolicy
from policy.modattn import ModAttnPolicy


@dataclass(frozen=True)
class MethodSpec:
    """One method.

    Attributes:
        name: the method's name everywhere (CLI, checkpoints, results, GUI).
        policy_class: the `Policy` subclass.
        needs_image: it cannot be built without a camera image (so not for the cosine toy).
    """

    name: str
    policy_class: type[Policy]
    needs_image: bool = False

    @property
    def options_class(self) -> type:
        """The dataclass `PolicyConfig.method_options` is read into."""
        return self.policy_class.options_class

    @property
    def uses_history(self) -> bool:
        """It reads the previous window (Diff-Control, BC-Z LSTM)."""
        return self.policy_class.uses_history

    @property
    def stochastic(self) -> bool:
        """Its windows differ from call to call (the diffusion methods)."""
        return self.policy_class.stochastic

    # The hooks of `policy.base.Policy`, which the app reads here instead of naming a method.
    @property
    def checkpoint_method(self) -> str:
        """The method whose checkpoint folder it reads (its own, or BID's Diffusion Policy)."""
        return self.policy_class.checkpoint_method or self.name

    @property
    def trainable(self) -> bool:
        """`diffcontrol train` can train it (else `not_trainable` says why not)."""
        return self.policy_class.not_trainable is None

    @property
    def not_trainable(self) -> str | None:
        return self.policy_class.not_trainable

    def load(self, path, task: str | None = None, device="cpu") -> Policy:
        """The policy of checkpoint directory `path` (its `checkpoint_method`'s folder).

        Raises policy.errors.CheckpointError with the reason when it cannot be loaded."""
        return self.policy_class.load(Path(path), self.name, task=task, device=device)

    def checkpoint_identity(self, path) -> tuple[dict, str]:
        """What besides the checkpoint in `path` decides its windows: (record entries, a
        string for the cache key); ({}, "") for a method that is its checkpoint."""
        return self.policy_class.checkpoint_identity(Path(path))


SPECS: dict[str, MethodSpec] = {
    spec.name: spec
    for spec in (
        MethodSpec("diff_control", DiffControlPolicy),
        MethodSpec("diffusion_policy", DiffusionPolicy),
        MethodSpec("image_bc", ImageBCPolicy, needs_image=True),
        MethodSpec("modattn", ModAttnPolicy, needs_image=True),
        MethodSpec("bcz_lstm", BCZLSTMPolicy, needs_image=True),
        # BID decodes a trained Diffusion Policy; it has no weights or training of its own.
        MethodSpec("bid", BidPolicy),
    )
}
assert tuple(SPECS) == METHODS, "policy.config.METHODS and the registry disagree"


def method_spec(method: str) -> MethodSpec:
    if method not in SPECS:
        raise ConfigError(f"Unknown method {method!r}; expected one of {', '.join(SPECS)}.")
    return SPECS[method]


def policy_class(method: str) -> type[Policy]:
    return method_spec(method).policy_class


def build_policy(config: PolicyConfig) -> Policy:
    """A freshly initialised policy for `config.method`."""
    return policy_class(config.method)(config)
