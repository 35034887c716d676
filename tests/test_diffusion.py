import numpy as np
import pytest
import torch

from policy.errors import ConfigError
from tests.policy_helpers import random_batch, tiny_policy


def test_ddpm_loss_falls_on_a_small_fixed_batch():
    policy = tiny_policy(seed=0)
    batch = random_batch(policy.config, batch=16, seed=0)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)

    def mean_loss():
        torch.manual_seed(123)
        with torch.no_grad():
            return float(np.mean([policy.compute_loss(batch).item() for _ in range(20)]))

    first = mean_loss()
    for _ in range(150):
        loss = policy.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert mean_loss() < 0.6 * first


def test_seeded_sampling_repeats_and_seeds_differ():
    policy = tiny_policy()
    obs = {"state": torch.tensor([[0.3]])}
    for sampler in ("ddim", "ddpm"):
        a = policy.sample(
            obs, num_samples=4, generator=torch.Generator().manual_seed(5), sampler=sampler
        )
        b = policy.sample(
            obs, num_samples=4, generator=torch.Generator().manual_seed(5), sampler=sampler
        )
        c = policy.sample(
            obs, num_samples=4, generator=torch.Generator().manual_seed(6), sampler=sampler
        )
        assert torch.equal(a, b)
        assert not torch.allclose(a, c)


def test_n_samples_for_one_observation_are_one_batched_call_in_the_action_range():
    policy = tiny_policy(action_dim=2)
    policy.action_normalizer.set_stats([0.0, -5.0], [1.0, 5.0])
    calls = []
    hook = policy.unet.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    out = policy.sample({"state": torch.zeros(3, 1)}, num_samples=5, steps=4)
    hook.remove()
    assert out.shape == (3, 5, 8, 2)
    assert calls == [15] * 4  # one forward per denoising step, all 15 windows together
    assert out[..., 0].min() >= 0.0 and out[..., 0].max() <= 1.0
    assert out[..., 1].min() >= -5.0 and out[..., 1].max() <= 5.0


@pytest.mark.parametrize(
    "bad", [{"state": torch.zeros(2, 4)}, {}, {"state": torch.tensor([[float("nan")]])}]
)
def test_bad_observations_are_rejected_with_a_message(bad):
    with pytest.raises(ConfigError):
        tiny_policy().sample(bad)


def test_wrong_action_shape_in_a_batch_is_rejected():
    policy = tiny_policy()
    batch = random_batch(policy.config)
    batch["action"] = batch["action"][:, :5]
    with pytest.raises(ConfigError, match=r"'action' should have shape \(B, 8, 1\)"):
        policy.compute_loss(batch)


def test_denoising_steps_out_of_range_are_rejected():
    with pytest.raises(ConfigError, match="between 1 and 20"):
        tiny_policy().sample({"state": torch.zeros(1, 1)}, steps=50)
