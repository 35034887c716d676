"""scripts/drum_consensus.py: executing the medoid of K sampled windows."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from policy.normalizer import MinMaxNormalizer
from tests.policy_helpers import load_script


@pytest.fixture(scope="module")
def consensus():
    return load_script("drum_consensus")


def test_the_medoid_is_the_majoritys_window_in_scaled_units(consensus):
    strike, hover = np.zeros((4, 2)), np.zeros((4, 2))
    strike[1:3, 0] = -1.0  # the stick goes down for two steps
    windows = np.stack([hover, strike, strike + 0.01, strike - 0.01, hover + 0.02])
    assert consensus.medoid(windows, np.ones(2)) in (1, 2, 3)  # one of the three strikes
    # each channel counts in units of its range: a small move of a channel whose range is
    # small is a large one
    three = np.array([[[0.0, 0.0]], [[0.5, 1e-3]], [[1.0, 0.0]]])
    assert consensus.medoid(three, np.ones(2)) == 1
    assert consensus.medoid(three, np.array([1.0, 1e-4])) == 0


def test_the_executor_executes_the_medoid_and_keeps_every_sample(consensus, monkeypatch):
    from policy.runner import WindowExecutor

    drawn = np.zeros((5, 4, 2))
    drawn[[1, 2, 3], 1:3, 0] = -1.0  # three samples strike, two hover
    asked = []

    def fake_sample(self, obs, num_samples=1, prev_window=None, denoising_steps=None):
        asked.append(num_samples)
        return drawn[:num_samples]

    monkeypatch.setattr(WindowExecutor, "sample", fake_sample)
    consensus.execute_medoids(5)
    norm = MinMaxNormalizer(2)
    norm.set_stats([0.0, 0.0], [1.0, 1.0])
    me = SimpleNamespace(policy=SimpleNamespace(action_normalizer=norm))
    one = WindowExecutor.sample(me, {}, 1)
    assert asked == [5] and one.shape == (1, 4, 2) and one[0, 1, 0] == -1.0
    every = WindowExecutor.sample(me, {}, 5)
    assert sorted(map(tuple, every.reshape(5, -1))) == sorted(map(tuple, drawn.reshape(5, -1)))


def test_too_few_samples_or_no_eval_arguments_are_refused(consensus, capsys):
    with pytest.raises(SystemExit):
        consensus.main(["--samples", "1", "--", "--task", "drum"])
    assert "at least 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        consensus.main(["--samples", "4"])
    assert "after `--`" in capsys.readouterr().err


def _executor(prev=None, gated_sees=None):
    norm = MinMaxNormalizer(2)
    norm.set_stats([0.0, 0.0], [1.0, 1.0])
    options = SimpleNamespace(transition_when="blocked" if gated_sees is not None else "always")
    policy = SimpleNamespace(
        action_normalizer=norm,
        options=options,
        config=SimpleNamespace(execution_horizon=2),
        # the gate: the previous window where the frame is blocked, none where it sees
        previous_for=lambda obs, prev: None if gated_sees else prev,
    )
    return SimpleNamespace(policy=policy, prev_window=prev, _obs_batch=lambda obs: {"image": 0})


def _fake_draws(monkeypatch, drawn):
    from policy.runner import WindowExecutor

    asked = []

    def fake_sample(self, obs, num_samples=1, prev_window=None, denoising_steps=None):
        asked.append(num_samples)
        return drawn[:num_samples]

    monkeypatch.setattr(WindowExecutor, "sample", fake_sample)
    return WindowExecutor, asked


def test_the_mean_and_the_coherent_pick_and_the_null(consensus, monkeypatch):
    drawn = np.stack([np.full((4, 2), v) for v in (0.0, 1.0, 5.0)])
    prev = np.zeros((4, 2))
    prev[2:] = 4.9  # its last two steps, the ones a new window shares, lie near the third draw
    executor, _ = _fake_draws(monkeypatch, drawn)
    consensus.execute_medoids(3, "mean")
    assert np.allclose(executor.sample(_executor(prev), {}, 1)[0], 2.0)
    _fake_draws(monkeypatch, drawn)
    consensus.execute_medoids(3, "coherent")
    assert np.allclose(executor.sample(_executor(prev), {}, 1)[0], 5.0)
    # no previous window (an episode's first): the first draw, as plain sampling
    assert np.allclose(executor.sample(_executor(None), {}, 1)[0], 0.0)
    _fake_draws(monkeypatch, drawn[::-1].copy())
    consensus.execute_medoids(3, "first")
    assert np.allclose(executor.sample(_executor(prev), {}, 1)[0], 5.0)
    with pytest.raises(ValueError, match="pick should be one of"):
        consensus.execute_medoids(3, "vote")


def test_blocked_only_picks_behind_the_board_and_samples_one_window_elsewhere(
    consensus, monkeypatch
):
    drawn = np.stack([np.full((4, 2), v) for v in (0.0, 1.0, 5.0)])
    prev = np.zeros((4, 2))
    executor, asked = _fake_draws(monkeypatch, drawn)
    consensus.execute_medoids(3, "mean", blocked_only=True)
    assert np.allclose(executor.sample(_executor(prev, gated_sees=False), {}, 1)[0], 2.0)
    assert asked == [3]
    assert np.allclose(executor.sample(_executor(prev, gated_sees=True), {}, 1)[0], 0.0)
    assert np.allclose(executor.sample(_executor(None, gated_sees=False), {}, 1)[0], 0.0)
    assert asked == [3, 1, 1]
    with pytest.raises(SystemExit, match="transition_when"):
        executor.sample(_executor(prev), {}, 1)  # not a gated Diff-Control
