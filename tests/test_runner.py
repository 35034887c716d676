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


def test_replanning_every_k_executes_k_and_keeps_the_window_training_pairs_with(dc):
    """W = 8, h = 4, k = 2: after each call the condition of the next one covers
    [t - h, t - h + W) of that next call: the last h executed actions, then the newest
    window's rest; with k = h it is the newest window itself, as without the option."""
    obs = {"state": np.array([0.2], dtype=np.float32)}
    ex = WindowExecutor(dc, seed=3, replan_every=2)
    a0 = ex.act(obs)
    w0 = ex.last_window.copy()
    assert a0.shape == (2, 1) and np.array_equal(a0, w0[:2])
    # Two executed before the next call at step 2: [-2, 6) = the first action padded, then w0.
    assert np.array_equal(ex.prev_window, np.concatenate([w0[:1], w0[:1], w0[:6]]))
    a1 = ex.act(obs)
    w1 = ex.last_window.copy()
    # The call at step 4 is conditioned on [0, 8): a0, a1, then w1 from its third action.
    assert np.array_equal(ex.prev_window, np.concatenate([a0, a1, w1[2:6]]))
    ex.act(obs)
    w2 = ex.last_window.copy()
    assert np.array_equal(ex.prev_window, np.concatenate([a1, w2[:2], w2[2:6]]))
    same = WindowExecutor(dc, seed=3, replan_every=4)
    default = WindowExecutor(dc, seed=3)
    for _ in range(3):
        assert np.array_equal(same.act(obs), default.act(obs))
        assert np.array_equal(same.prev_window, same.last_window)
        assert np.array_equal(same.prev_window, default.prev_window)
    ex.reset()
    ex.act(obs)
    assert np.array_equal(ex.prev_window[:2], np.repeat(ex.last_window[:1], 2, axis=0))
    for bad in (0, 5):
        with pytest.raises(ConfigError, match="between 1 and the execution horizon h = 4"):
            WindowExecutor(dc, replan_every=bad)


def test_without_history_no_window_is_conditioned_on_the_previous_one(dc):
    obs = {"state": np.array([0.0], dtype=np.float32)}
    lo, hi = np.full((8, 1), -1.0, np.float32), np.full((8, 1), 1.0, np.float32)
    ex = WindowExecutor(dc, seed=0, history=False)
    a = ex.sample(obs, 2, prev_window=lo)
    ex.reset()
    b = ex.sample(obs, 2, prev_window=hi)
    ex.reset()
    np.testing.assert_array_equal(a, b)  # with a history these differ (the test above)
    np.testing.assert_array_equal(a, ex.sample(obs, 2))  # the episode's first window's draw
    ex.reset()
    ex.act(obs)
    assert ex.prev_window is not None  # the executed window is still kept
    second = ex.act(obs)
    ex.reset()
    ex.act(obs)
    ex.prev_window = hi  # another history changes nothing
    np.testing.assert_array_equal(ex.act(obs), second)
