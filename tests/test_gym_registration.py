"""The task envs are registered gymnasium envs: `gymnasium.make` builds them with the usual
wrappers, `scenes.make` returns that, and an ended episode cannot be stepped on."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

import scenes
from scenes.config import task_config
from scenes.errors import ActionError, SceneError


def wrappers(env) -> list[type]:
    found = []
    while isinstance(env, gymnasium.Wrapper):
        found.append(type(env))
        env = env.env
    return found


@pytest.mark.parametrize(
    "task, env_id", [("duck", "diffcontrol/DuckScoop-v0"), ("drum", "diffcontrol/DrumBeats-v0")]
)
def test_gymnasium_make_builds_the_wrapped_task_env(task, env_id):
    env = gymnasium.make(env_id, camera=False)
    try:
        assert env.spec.id == env_id
        assert env.spec.max_episode_steps == task_config(task).max_episode_steps
        assert {TimeLimit, OrderEnforcing, PassiveEnvChecker} <= set(wrappers(env))
        assert type(env.unwrapped).__name__ == {"duck": "DuckEnv", "drum": "DrumEnv"}[task]
    finally:
        env.close()
    made = scenes.make(task, camera=False)
    try:
        assert made.spec.id == env_id and wrappers(made) == wrappers(env)
    finally:
        made.close()


@pytest.fixture(scope="module")
def drum():
    env = scenes.make("drum", camera=False)
    yield env
    env.close()


def test_stepping_before_reset_is_refused():
    env = scenes.make("duck", camera=False)
    try:
        with pytest.raises(ResetNeeded):
            env.step(np.zeros(7))
    finally:
        env.close()


def test_stepping_past_the_end_of_an_episode_raises_until_reset(drum):
    obs, info = drum.reset(seed=0)
    hold = np.concatenate([info["ee_pos"], [0.0, 0.0, 0.0, 0.0]])  # stay put: the time limit
    steps, truncated = 0, False
    while not truncated:
        obs, _, terminated, truncated, info = drum.step(hold)
        steps += 1
        assert not terminated
    assert steps == task_config("drum").max_episode_steps and info["failure"] == "time limit"
    with pytest.raises(SceneError, match="episode ended at step .*call reset"):
        drum.step(hold)
    drum.reset(seed=0)
    drum.step(hold)  # a new episode steps again


def test_a_complex_action_is_refused_not_cast(drum):
    _, info = drum.reset(seed=0)
    action = np.concatenate([info["ee_pos"], [0.0, 0.0, 0.0, 0.0]]).astype(complex)
    action[2] += 0.05j
    with pytest.raises(ActionError, match="real numbers"):
        drum.step(action)
    drum.step(action.real)  # and the env is unharmed
