"""The scripted experts do their tasks; the 100-seed success rates are a slow test."""

from __future__ import annotations

import numpy as np
import pytest

import scenes


def run_episode(env, policy, seed):
    obs, info = env.reset(seed=seed)
    actions = []
    while True:
        action = policy(obs, info)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info, np.array(actions)


@pytest.fixture(scope="module")
def duck():
    env = scenes.make("duck", camera=False)
    yield env
    env.close()


@pytest.fixture(scope="module")
def drum():
    env = scenes.make("drum", camera=False)
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_duck_expert_scoops_the_duck(duck, seed):
    info, actions = run_episode(duck, scenes.expert(duck), seed)
    assert info["success"] and info["failure"] == ""
    assert info["duck_height"] > 0.005 and info["in_ladle"]
    assert 40 <= len(actions) <= 100


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_drum_expert_hits_three_times_and_rests(drum, seed):
    info, actions = run_episode(drum, scenes.expert(drum), seed)
    assert info["success"] and info["hits"] == 3
    assert 40 <= len(actions) <= 100


def test_drum_hover_is_the_same_before_the_first_and_after_the_last_strike(drum):
    """What makes the drum stateful: the pose alone cannot tell the count."""
    policy = scenes.expert(drum)
    obs, info = drum.reset(seed=5)
    poses, hits = [], []
    while True:
        obs, _, terminated, truncated, info = drum.step(policy(obs, info))
        poses.append(obs["ee_pose"])
        hits.append(info["hits"])
        if terminated or truncated:
            break
    hits = np.array(hits)
    first = int(np.argmax(hits >= 1))
    before = poses[first - 2]  # hovering, about to start
    after = poses[-1]  # resting, done
    np.testing.assert_allclose(before[:6], after[:6], atol=0.003)
    # The three strikes fit inside one window of the task config.
    third = int(np.argmax(hits >= 3))
    assert third - first < scenes.task_config("drum").window


def test_experts_vary_between_seeds(drum, duck):
    for env in (drum, duck):
        _, a = run_episode(env, scenes.expert(env), 10)
        _, b = run_episode(env, scenes.expert(env), 11)
        assert len(a) != len(b) or not np.allclose(a, b)


def test_expert_refuses_other_envs():
    class NotATask:
        unwrapped = object()

    with pytest.raises(scenes.SceneError):
        scenes.expert(NotATask())
