"""Small policies for tests: built in milliseconds, trained in seconds."""

from __future__ import annotations

import torch

from policy.config import PolicyConfig
from policy.registry import build_policy

TINY_UNET = {"down_dims": [16, 32], "kernel_size": 3, "n_groups": 8, "step_embed_dim": 16}


def tiny_config(
    method: str = "diffusion_policy", window: int = 8, horizon: int = 4, **kw
) -> PolicyConfig:
    options = {"unet": dict(TINY_UNET), "num_train_timesteps": 20, "inference_steps": 5}
    options.update(kw.pop("method_options", {}))
    return PolicyConfig(
        method=method,
        task="cosine",
        action_dim=kw.pop("action_dim", 1),
        window=window,
        execution_horizon=horizon,
        state_dim=kw.pop("state_dim", 1),
        method_options=options,
        **kw,
    )


def tiny_policy(method: str = "diffusion_policy", seed: int = 0, **kw):
    torch.manual_seed(seed)
    policy = build_policy(tiny_config(method, **kw))
    policy.fit_normalizers(
        torch.linspace(-1, 1, 50)[:, None].repeat(1, policy.config.action_dim),
        torch.linspace(-1, 1, 50)[:, None].repeat(1, max(policy.config.state_dim, 1)),
    )
    return policy


def random_batch(config: PolicyConfig, batch: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shape = (batch, config.window, config.action_dim)
    return {
        "action": torch.rand(shape, generator=g) * 2 - 1,
        "prev_action": torch.rand(shape, generator=g) * 2 - 1,
        "state": torch.rand(batch, config.state_dim, generator=g) * 2 - 1,
    }


def trained_like_base(seed: int = 1, **kw):
    """A tiny Diffusion Policy moved away from its initialisation, as a trained base would be
    (the base a Diff-Control is built on in tests)."""
    policy = tiny_policy("diffusion_policy", seed=seed, **kw)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy


def load_script(name: str):
    """The module of scripts/<name>.py (the scripts are not a package)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
