import numpy as np
import pytest
import torch

from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from policy.runner import WindowExecutor
from tests.policy_helpers import tiny_policy


@pytest.fixture
def dc():
    policy = DiffControlPolicy.from_base(tiny_policy(seed=2))
    with torch.no_grad():  # a transition model that has learned something
        for p in policy.transition.parameters():
            p.add_(0.05)
    return policy


def test_act_executes_the_first_h_actions_and_keeps_the_window_as_the_next_condition(dc):
    ex = WindowExecutor(dc, seed=0)
    obs = {"state": np.array([0.1], dtype=np.float32)}
    assert ex.prev_window is None  # the first window of an episode comes from the base
    actions = ex.act(obs, num_samples=3)
    assert actions.shape == (4, 1)
    assert np.array_equal(actions, ex.last_window[:4])
    assert ex.last_samples.shape == (3, 8, 1)
    assert np.array_equal(ex.prev_window, ex.last_window)
    first = ex.prev_window.copy()
    ex.act(obs)
    assert not np.array_equal(ex.prev_window, first)
    assert ex.last_latency_ms > 0


def test_reset_forgets_the_history_and_a_seed_repeats_the_episode(dc):
    ex = WindowExecutor(dc, seed=4)
    obs = {"state": np.array([0.3], dtype=np.float32)}
    run1 = [ex.act(obs) for _ in range(3)]
    ex.reset()
    assert ex.prev_window is None
    run2 = [ex.act(obs) for _ in range(3)]
    assert all(np.array_equal(a, b) for a, b in zip(run1, run2, strict=True))


def test_sampling_for_display_does_not_change_the_state(dc):
    ex = WindowExecutor(dc, seed=0)
    obs = {"state": np.array([0.3], dtype=np.float32)}
    ex.act(obs)
    prev = ex.prev_window.copy()
    windows = ex.sample(obs, num_samples=5, prev_window=np.zeros((8, 1), dtype=np.float32))
    assert windows.shape == (5, 8, 1)
    assert np.array_equal(ex.prev_window, prev)


def test_the_previous_window_steers_diff_control_but_not_diffusion_policy(dc):
    obs = {"state": np.array([0.0], dtype=np.float32)}
    lo, hi = np.full((8, 1), -1.0, np.float32), np.full((8, 1), 1.0, np.float32)
    for policy, should_differ in ((dc, True), (tiny_policy(seed=2), False)):
        ex = WindowExecutor(policy, seed=0)
        a = ex.sample(obs, 2, prev_window=lo)
        ex.reset()
        b = ex.sample(obs, 2, prev_window=hi)
        assert (not np.allclose(a, b)) == should_differ


@pytest.mark.parametrize(
    "obs,match",
    [({}, "needs observation 'state'"), ({"state": np.array([np.nan])}, "NaN")],
)
def test_bad_observations_are_refused(dc, obs, match):
    with pytest.raises(ConfigError, match=match):
        WindowExecutor(dc).act(obs)


def test_bad_previous_windows_are_refused(dc):
    with pytest.raises(ConfigError, match=r"shape \(8, 1\)"):
        WindowExecutor(dc).reset(prev_window=np.zeros((3, 1)))
    with pytest.raises(ConfigError, match="NaN"):
        WindowExecutor(dc).reset(prev_window=np.full((8, 1), np.nan))


def test_reset_waits_for_a_window_still_sampling_so_seeded_episodes_repeat(dc):
    """An episode abandoned while `submit` samples (the demo's Reset during a replan): the
    next episode's reset waits for it, so the seeded generator is not drawn from twice."""
    import threading

    obs = {"state": np.array([0.2], dtype=np.float32)}
    ex = WindowExecutor(dc, seed=5)
    want = ex.sample(obs)
    gate = threading.Event()
    sample = ex.sample

    def slow_sample(*args, **kwargs):
        gate.wait(5.0)
        return sample(*args, **kwargs)

    ex.sample = slow_sample
    future = ex.submit(obs)
    threading.Timer(0.3, gate.set).start()
    ex.reset(seed=5)
    assert future.done()  # reset waited for it ...
    ex.sample = sample
    np.testing.assert_array_equal(ex.sample(obs), want)  # ... and then seeded the generator
    ex.close()
