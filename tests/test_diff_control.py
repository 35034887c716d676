"""Diff-Control's defining properties: equal to its base at initialisation, and a stage two
that trains only the transition model."""

import pytest
import torch

from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from tests.policy_helpers import random_batch, trained_like_base


@pytest.fixture
def base():
    return trained_like_base(action_dim=2, state_dim=3)


def test_fresh_diff_control_predicts_exactly_the_base_noise(base):
    dc = DiffControlPolicy.from_base(base)
    torch.manual_seed(0)
    for _ in range(5):
        x = torch.randn(6, 8, 2)
        t = torch.randint(0, 20, (6,))
        obs = {"state": torch.randn(6, 3)}
        prev = torch.randn(6, 8, 2) * 3
        eps_base = base.predict_noise(x, t, base.encode_obs(obs))
        eps_dc = dc.predict_noise(x, t, dc.encode_obs(obs), prev)
        assert torch.equal(eps_base, eps_dc)


def test_fresh_diff_control_samples_what_the_base_samples(base):
    dc = DiffControlPolicy.from_base(base)
    obs = {"state": torch.randn(2, 3)}
    a = base.sample(obs, num_samples=3, generator=torch.Generator().manual_seed(7))
    b = dc.sample(
        obs,
        num_samples=3,
        prev_action=torch.randn(2, 8, 2),
        generator=torch.Generator().manual_seed(7),
    )
    assert torch.allclose(a, b, atol=1e-6)


def test_the_transition_copy_starts_from_the_base_weights(base):
    dc = DiffControlPolicy.from_base(base)
    for (name, p_base), p_copy in zip(
        base.unet.down.named_parameters(), dc.transition.down.parameters(), strict=True
    ):
        assert torch.equal(p_base, p_copy), name


def test_stage_two_changes_the_copy_and_leaves_the_base_bit_identical(base):
    dc = DiffControlPolicy.from_base(base)
    before = {k: v.clone() for k, v in dc.state_dict().items()}
    params = list(dc.trainable_parameters())
    assert all(p.requires_grad for p in params)
    base_params = [p for n, p in dc.named_parameters() if not n.startswith("transition.")]
    assert base_params and not any(p.requires_grad for p in base_params)
    optimizer = torch.optim.AdamW(params, lr=1e-3)
    ids = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert ids == {id(p) for p in dc.transition.parameters()}
    for step in range(5):
        loss = dc.compute_loss(random_batch(dc.config, batch=8, seed=step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = dc.state_dict()
    changed = {k for k in after if not torch.equal(before[k], after[k])}
    assert changed, "the transition model did not train"
    assert all(k.startswith("transition.") for k in changed), sorted(changed)[:5]
    # the zero convolutions have moved off zero: the copy now steers the base
    assert dc.transition.zero_mid.weight.abs().sum() > 0


def test_without_a_previous_window_the_first_window_comes_from_the_base(base):
    dc = DiffControlPolicy.from_base(base)
    with torch.no_grad():
        for p in dc.transition.parameters():
            p.add_(0.1)
    obs = {"state": torch.randn(1, 3)}
    a = base.sample(obs, generator=torch.Generator().manual_seed(3))
    b = dc.sample(obs, prev_action=None, generator=torch.Generator().manual_seed(3))
    c = dc.sample(obs, prev_action=torch.ones(1, 8, 2), generator=torch.Generator().manual_seed(3))
    assert torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(a, c, atol=1e-3)


def test_a_previous_window_of_the_wrong_shape_is_rejected(base):
    dc = DiffControlPolicy.from_base(base)
    with pytest.raises(ConfigError, match=r"prev_action should have shape \(1, 8, 2\)"):
        dc.sample({"state": torch.randn(1, 3)}, prev_action=torch.zeros(1, 7, 2))


@pytest.fixture
def steered(base):
    """Diff-Control whose transition model has moved off its initialisation, as stage two
    leaves it: the zero convolutions are no longer zero."""
    dc = DiffControlPolicy.from_base(base)
    torch.manual_seed(5)
    with torch.no_grad():
        for p in dc.transition.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return dc.eval()


def test_the_prediction_follows_the_previous_windows_content(steered):
    """Not merely "a residual when a window is given": which window it is matters, row by row,
    and the same window gives the same prediction."""
    torch.manual_seed(0)
    x = torch.randn(4, 8, 2)
    t = torch.randint(0, 20, (4,))
    with torch.no_grad():
        cond = steered.encode_obs({"state": torch.randn(4, 3)})
        prev_a = torch.rand(4, 8, 2) * 2 - 1
        prev_b = torch.rand(4, 8, 2) * 2 - 1
        eps_a = steered.predict_noise(x, t, cond, prev_a)
        eps_a_again = steered.predict_noise(x, t, cond, prev_a.clone())
        eps_b = steered.predict_noise(x, t, cond, prev_b)
        mixed = prev_a.clone()
        mixed[0] = prev_b[0]
        eps_mixed = steered.predict_noise(x, t, cond, mixed)
    assert torch.equal(eps_a, eps_a_again)
    for row in range(4):
        assert not torch.allclose(eps_a[row], eps_b[row], atol=1e-4), row
    # Changing one row's previous window changes that row's prediction and no other.
    assert torch.allclose(eps_mixed[0], eps_b[0], atol=1e-5)
    assert torch.allclose(eps_mixed[1:], eps_a[1:], atol=1e-5)


def test_sampled_windows_follow_the_previous_window(steered):
    obs = {"state": torch.randn(1, 3)}
    prev_a = torch.linspace(-1, 1, 16).reshape(1, 8, 2)
    prev_b = -prev_a

    def sample(prev):
        return steered.sample(obs, 2, prev, generator=torch.Generator().manual_seed(11))

    assert torch.equal(sample(prev_a), sample(prev_a.clone()))
    assert not torch.allclose(sample(prev_a), sample(prev_b), atol=1e-4)


def test_the_first_of_n_sampled_windows_does_not_depend_on_n(steered):
    """The demo samples 8 windows and executes the first; evaluation samples one. From one
    seed the executed window is the same either way (docs/app.md)."""
    obs = {"state": torch.randn(1, 3)}
    prev = torch.linspace(-1, 1, 16).reshape(1, 8, 2)

    def first(n):
        windows = steered.sample(obs, n, prev, generator=torch.Generator().manual_seed(3))
        assert windows.shape[1] == n
        return windows[0, 0]

    for n in (2, 8):
        assert torch.allclose(first(n), first(1), atol=1e-5), n


def test_aligned_previous_reads_the_window_and_the_window_moved_h_steps_earlier():
    from policy.controlnet import AlignedPrevious

    prev = torch.arange(2 * 2 * 8, dtype=torch.float32).reshape(2, 2, 8)  # (B, A, W)
    out = AlignedPrevious(3)(prev)
    assert out.shape == (2, 4, 8)
    assert torch.equal(out[:, :2], prev)
    # step i of the moved copy is step i + h of the previous window: the action planned for
    # the same time; the last one is held over the h steps the previous window never reached
    assert torch.equal(out[:, 2:, :5], prev[:, :, 3:])
    assert torch.equal(out[:, 2:, 5:], prev[:, :, -1:].expand(-1, -1, 3))


def test_an_aligned_diff_control_reads_the_moved_window_and_starts_as_its_base(base):
    dc = DiffControlPolicy.from_base(base, align_previous=True)
    assert dc.transition.prev_encoder[0].shift == dc.config.execution_horizon == 4
    x, t = torch.randn(3, 8, 2), torch.randint(0, 20, (3,))
    obs = {"state": torch.randn(3, 3)}
    prev = torch.randn(3, 8, 2) * 3
    assert torch.equal(
        base.predict_noise(x, t, base.encode_obs(obs)),
        dc.predict_noise(x, t, dc.encode_obs(obs), prev),
    )
    # its encoder's first convolution reads 2A channels: the window and the moved window
    assert dc.transition.prev_encoder[1].block[0].in_channels == 2 * dc.config.action_dim


def test_an_aligned_diff_control_needs_a_horizon_below_its_window(base):
    with pytest.raises(ConfigError, match="align_previous needs an execution horizon below"):
        DiffControlPolicy.from_base(base, execution_horizon=8, align_previous=True)
    assert DiffControlPolicy.from_base(base, execution_horizon=2).config.execution_horizon == 2


def test_an_aligned_diff_control_survives_a_checkpoint(tmp_path, base):
    from policy.checkpoint import load_checkpoint, save_checkpoint

    dc = DiffControlPolicy.from_base(base, align_previous=True)
    with torch.no_grad():
        for p in dc.transition.parameters():
            p.add_(0.1 * torch.randn_like(p))
    back = load_checkpoint(save_checkpoint(tmp_path / "dc", dc))
    assert back.options.align_previous and back.transition.prev_encoder[0].shift == 4
    obs, prev = {"state": torch.randn(2, 3)}, torch.randn(2, 8, 2)
    a = dc.sample(obs, 2, prev, generator=torch.Generator().manual_seed(1))
    b = back.sample(obs, 2, prev, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
