"""Configuration shared by every method: what the task looks like to a policy.

A `PolicyConfig` describes the observation and action spaces, the window the policy predicts
and how much of it is executed. Method-specific settings (network widths, diffusion schedule,
...) live in `method_options`, an instance of the method's own options dataclass
(`policy.registry.MethodSpec.options_class`): a dict given there (from a checkpoint's JSON) is
parsed into it once, here, and `to_dict` writes it back as plain JSON values, so one JSON file
describes any checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from policy.errors import ConfigError

METHODS = ("diff_control", "diffusion_policy", "image_bc", "modattn", "bcz_lstm", "bid")
TASKS = ("cosine", "duck", "drum")


@dataclass
class PolicyConfig:
    """What a policy sees and does.

    Attributes:
        method: one of `METHODS`.
        task: one of `TASKS`.
        action_dim: A, the size of one action (7 for the arm: x, y, z, roll, pitch, yaw,
            gripper; 1 for the cosine toy).
        window: W, the number of future actions predicted at once, the window a_[W_t].
        execution_horizon: h, how many actions of each window are executed before the policy
            is called again. The previous window a_[W_{t-h}] that conditions Diff-Control is
            the one generated h steps earlier.
        state_dim: S, the size of the low-dimensional observation (the cosine value y_t, or
            the end-effector pose); 0 for none.
        image_size: side of the square RGB camera image the policy sees; None for no image.
        lang_dim: size of the frozen sentence embedding of the instruction; None for none.
        embedding_model: name of the frozen text encoder that made the embeddings.
        vision_width: channels of the first ResNet stage (64 is ResNet-18; smaller trains
            faster on a CPU).
        image_features: size of the image feature the observation encoder passes on.
        lang_features: size the instruction's embedding is projected to.
        method_options: the method's options dataclass (a dict of its fields is parsed).
    """

    method: str
    task: str
    action_dim: int
    window: int = 24
    execution_horizon: int = 12
    state_dim: int = 0
    image_size: int | None = None
    lang_dim: int | None = None
    embedding_model: str | None = None
    vision_width: int = 32
    image_features: int = 64
    lang_features: int = 32
    method_options: Any = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(
                f"Unknown method {self.method!r}; expected one of {', '.join(METHODS)}."
            )
        if self.task not in TASKS:
            raise ConfigError(f"Unknown task {self.task!r}; expected one of {', '.join(TASKS)}.")
        for name in ("action_dim", "window", "execution_horizon"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"`{name}` should be a positive integer. Got {name}={value!r}.")
        if self.execution_horizon > self.window:
            raise ConfigError(
                "The execution horizon cannot exceed the window it is taken from. Got "
                f"execution_horizon={self.execution_horizon}, window={self.window}."
            )
        if self.state_dim < 0:
            raise ConfigError(f"`state_dim` should be >= 0. Got state_dim={self.state_dim}.")
        if self.image_size is not None and self.image_size < 16:
            raise ConfigError(
                f"`image_size` should be at least 16 pixels. Got image_size={self.image_size}."
            )
        if self.state_dim == 0 and self.image_size is None and self.lang_dim is None:
            raise ConfigError(
                "A policy needs an observation: set state_dim, image_size or lang_dim."
            )
        for name in ("vision_width", "image_features", "lang_features"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"`{name}` should be a positive integer. Got {name}={value!r}.")
        self.method_options = parse_options(self.method, self.method_options)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON values (nested options dataclasses become dicts, tuples lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def for_method(self, method: str) -> PolicyConfig:
        """The same config for another method, keeping the options that method also has
        (Diff-Control's base is its `diffusion_policy`)."""
        data = self.to_dict()
        known = {f.name for f in dataclasses.fields(_options_class(method))}
        data["method_options"] = {k: v for k, v in data["method_options"].items() if k in known}
        return PolicyConfig.from_dict({**data, "method": method})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"Unknown policy config fields: {', '.join(unknown)}.")
        return cls(**data)


def _options_class(method: str) -> type:
    # Imported here: the registry imports every method, and every method imports this module.
    from policy.registry import method_spec

    return method_spec(method).options_class


def parse_options(method: str, data: Any) -> Any:
    """`data` (a dict, or an options dataclass) as `method`'s options dataclass."""
    cls = _options_class(method)
    if type(data) is cls:
        return data
    if dataclasses.is_dataclass(data):
        data = dataclasses.asdict(data)
    if not isinstance(data, dict):
        raise ConfigError(
            f"`method_options` should be a {cls.__name__} or a dict of its fields. Got {data!r}."
        )
    return options_from_dict(cls, data, method)


def options_from_dict(cls: type, data: Any, method: str) -> Any:
    """Build an options dataclass from a dict of its fields, rejecting unknown keys (an
    instance of `cls` is returned as it is)."""
    if type(data) is cls:
        return data
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"Unknown option(s) for method {method!r}: {', '.join(unknown)}. "
            f"Known: {', '.join(sorted(known))}."
        )
    return cls(**data)
