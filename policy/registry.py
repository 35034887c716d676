"""Method name -> policy class. Classes are imported on first use."""

from __future__ import annotations

import importlib

from policy.base import Policy
from policy.config import METHODS, PolicyConfig
from policy.errors import ConfigError

_CLASSES: dict[str, str] = {
    "diffusion_policy": "policy.diffusion_policy:DiffusionPolicy",
    "diff_control": "policy.diff_control:DiffControlPolicy",
    "image_bc": "policy.image_bc:ImageBCPolicy",
    "bcz_lstm": "policy.bcz_lstm:BCZLSTMPolicy",
    "modattn": "policy.modattn:ModAttnPolicy",
}
assert set(_CLASSES) == set(METHODS)


def policy_class(method: str) -> type[Policy]:
    if method not in _CLASSES:
        raise ConfigError(f"Unknown method {method!r}; expected one of {', '.join(METHODS)}.")
    module_name, class_name = _CLASSES[method].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        raise ConfigError(
            f"Method {method!r} is not built yet ({module_name} is missing)."
        ) from exc
    return getattr(module, class_name)


def build_policy(config: PolicyConfig) -> Policy:
    """A freshly initialised policy for `config.method`."""
    return policy_class(config.method)(config)
