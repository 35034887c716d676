import pytest
import torch

from policy.config import PolicyConfig
from policy.errors import ConfigError
from policy.registry import build_policy
from policy.unet import ConditionalUnet1D, UNetOptions


@pytest.mark.parametrize(
    "dims,window,action_dim,kernel",
    [((16,), 5, 1, 3), ((16, 32), 8, 7, 5), ((16, 32, 64), 24, 7, 5), ((8, 16, 32, 64), 16, 2, 3)],
)
def test_output_has_the_shape_of_the_window(dims, window, action_dim, kernel):
    opts = UNetOptions(down_dims=dims, kernel_size=kernel, n_groups=8, step_embed_dim=16)
    opts.check_window(window)
    net = ConditionalUnet1D(action_dim, obs_dim=5, opts=opts)
    x = torch.randn(3, window, action_dim)
    out = net(x, torch.tensor([0, 5, 9]), torch.randn(3, 5))
    assert out.shape == x.shape
    assert torch.isfinite(out).all()


def test_film_scale_false_is_bias_only_and_still_works():
    opts = UNetOptions(down_dims=(16, 32), n_groups=8, step_embed_dim=16, film_scale=False)
    net = ConditionalUnet1D(2, 3, opts)
    assert net(torch.randn(2, 8, 2), torch.tensor([1, 2]), torch.randn(2, 3)).shape == (2, 8, 2)


def test_the_condition_changes_the_output():
    torch.manual_seed(0)
    net = ConditionalUnet1D(1, 2, UNetOptions(down_dims=(16, 32), n_groups=8, step_embed_dim=16))
    x = torch.randn(1, 8, 1)
    a = net(x, torch.tensor([3]), torch.tensor([[0.0, 1.0]]))
    b = net(x, torch.tensor([3]), torch.tensor([[1.0, 0.0]]))
    assert not torch.allclose(a, b)


def test_a_window_the_depth_cannot_halve_is_rejected_naming_both():
    cfg = PolicyConfig(
        method="diffusion_policy",
        task="cosine",
        action_dim=1,
        window=10,
        execution_horizon=5,
        state_dim=1,
        method_options={"unet": {"down_dims": [16, 32, 64]}},
    )
    with pytest.raises(ConfigError, match=r"factor 4 \(3 levels\).*window=10"):
        build_policy(cfg)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"down_dims": (12, 24)}, "multiple of n_groups"),
        ({"kernel_size": 4}, "kernel_size"),
        ({"down_dims": ()}, "at least one level"),
        ({"step_embed_dim": 7}, "step_embed_dim"),
    ],
)
def test_impossible_unet_options_are_rejected(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        UNetOptions(**kwargs)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"method": "gpt"}, "Unknown method 'gpt'"),
        ({"task": "juggle"}, "Unknown task 'juggle'"),
        ({"execution_horizon": 30}, "cannot exceed"),
        ({"window": 0}, "window"),
        ({"state_dim": 0}, "needs an observation"),
    ],
)
def test_impossible_policy_configs_are_rejected(kwargs, match):
    base = dict(
        method="diffusion_policy",
        task="cosine",
        action_dim=1,
        window=24,
        execution_horizon=12,
        state_dim=1,
    )
    base.update(kwargs)
    with pytest.raises(ConfigError, match=match):
        PolicyConfig(**base)


def test_unknown_method_option_is_rejected():
    with pytest.raises(ConfigError, match="num_train_steps"):
        PolicyConfig(
            method="diffusion_policy",
            task="cosine",
            action_dim=1,
            state_dim=1,
            method_options={"unet": {}, "num_train_steps": 3},
        )
