"""The duck and drum environments as a user of `scenes.make` sees them."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scenes
from scenes.errors import ActionError, SceneError


@pytest.fixture(scope="module")
def duck():
    env = scenes.make("duck")
    yield env
    env.close()


@pytest.fixture(scope="module")
def drum():
    env = scenes.make("drum")
    yield env
    env.close()


@pytest.fixture(params=["duck", "drum"])
def env(request, duck, drum):
    return {"duck": duck, "drum": drum}[request.param]


def test_unknown_task_names_the_valid_ones():
    with pytest.raises(SceneError, match="duck, drum"):
        scenes.make("piano")
    with pytest.raises(SceneError, match="duck, drum"):
        scenes.task_config("piano")


def test_unknown_option_is_refused():
    with pytest.raises(SceneError, match="Unknown option"):
        scenes.make("drum", colour="red")


def test_reset_and_step_give_the_documented_observation_and_info(env):
    obs, info = env.reset(seed=1)
    assert obs["image"].shape == (96, 96, 3) and obs["image"].dtype == np.uint8
    assert obs["ee_pose"].shape == (7,) and obs["ee_pose"].dtype == np.float64
    assert obs["image"].std() > 5, "the camera shows a scene, not a blank frame"
    action = obs["ee_pose"].copy()
    action[2] -= 0.02
    obs, reward, terminated, truncated, info = env.step(action)
    for key in ("success", "sim_time", "target_pos", "ee_pos", "failure"):
        assert key in info
    assert info["hits" if env.unwrapped.task == "drum" else "duck_height"] is not None
    assert info["sim_time"] == pytest.approx(0.1)
    assert info["target_pos"].shape == (3,) and info["ee_pos"].shape == (3,)
    assert not terminated and not truncated and info["failure"] == ""
    np.testing.assert_allclose(obs["ee_pose"][:3], action[:3], atol=0.005)
    u = env.unwrapped
    assert u.control_dt == pytest.approx(0.1) and isinstance(u.instruction, str)
    assert u.instruction in scenes.task_config(u.task).instructions


@pytest.mark.filterwarnings("ignore:.*(symmetric|infinity).*")
def test_check_env_passes(env):
    check_env(env.unwrapped, skip_render_check=True)


def test_same_seed_and_actions_give_the_same_states(env):
    policy = scenes.expert(env)
    obs, info = env.reset(seed=7)
    actions, states, images = [], [], []
    for _ in range(15):
        action = policy(obs, info)
        obs, _, _, _, info = env.step(action)
        actions.append(action)
        states.append(env.unwrapped.data.qpos.copy())
        images.append(obs["image"])
    obs, info = env.reset(seed=7)
    for action, state, image in zip(actions, states, images, strict=True):
        obs, _, _, _, info = env.step(action)
        np.testing.assert_array_equal(env.unwrapped.data.qpos, state)
        np.testing.assert_array_equal(obs["image"], image)
    other, _ = env.reset(seed=8)
    assert not np.array_equal(env.unwrapped.data.qpos, states[0])


@pytest.mark.parametrize(
    "bad",
    [
        [np.nan] * 7,
        [0.4, 0.0, np.inf, 0, 0, 0, 0],
        [0.4, 0.0, 0.3],
        np.zeros((2, 7)),
        ["a"] * 7,
        None,
    ],
    ids=["nan", "inf", "short", "2d", "strings", "none"],
)
def test_bad_actions_raise_and_change_nothing(drum, bad):
    drum.reset(seed=0)
    data = drum.unwrapped.data
    before = (data.qpos.copy(), data.qvel.copy(), data.ctrl.copy(), data.time)
    with pytest.raises(ActionError):
        drum.step(bad)
    np.testing.assert_array_equal(data.qpos, before[0])
    np.testing.assert_array_equal(data.qvel, before[1])
    np.testing.assert_array_equal(data.ctrl, before[2])
    assert data.time == before[3]


def test_targets_outside_the_workspace_are_clipped(duck):
    obs, _ = duck.reset(seed=0)
    far = np.array([3.0, -3.0, 2.0, 2.5, -2.5, 0.0, 5.0])
    for _ in range(10):
        obs, *_ = duck.step(far)
    u = duck.unwrapped
    low, high = u.workspace
    clipped = u.clip_action(far)
    assert np.all(clipped[:3] >= low) and np.all(clipped[:3] <= high)
    assert np.linalg.norm(clipped[:3] - u.reach_centre) <= u.reach_radius + 1e-9
    # The clipped target is one the arm really reaches.
    np.testing.assert_allclose(obs["ee_pose"][:3], clipped[:3], atol=0.005)
    np.testing.assert_allclose(obs["ee_pose"][3:5], [0.6, -0.6], atol=0.02)


def test_occluder_blocks_the_camera(drum):
    obs, _ = drum.reset(seed=0)
    u = drum.unwrapped
    u.set_occluded(True)
    assert u.occluded
    blocked = drum.step(obs["ee_pose"])[0]["image"]
    u.set_occluded(False)
    clear = drum.step(obs["ee_pose"])[0]["image"]

    def near_median(image):  # fraction of pixels within 40 levels of the median colour
        pixels = image.reshape(-1, 3).astype(int)
        return (np.abs(pixels - np.median(pixels, axis=0)).max(axis=1) < 40).mean()

    # The board is one shaded grey that fills the frame; the scene behind it is not.
    assert near_median(blocked) > 0.99
    assert near_median(clear) < 0.8
    assert u.model.body("occluder").mocapid[0] >= 0


def test_image_size_224_on_request():
    env = scenes.make("drum", image_size=224, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (224, 224, 3)
    np.testing.assert_array_equal(env.render(), obs["image"])
    env.close()
    with pytest.raises(SceneError, match="image_size"):
        scenes.make("drum", image_size=3)


def test_task_config_windows_and_instructions():
    for task in ("duck", "drum"):
        cfg = scenes.task_config(task)
        assert cfg.window % 4 == 0 and 0 < cfg.execution_horizon <= cfg.window
        assert len(set(cfg.instructions)) >= 8
        assert cfg.control_hz == 10 and cfg.substeps == 50


def test_skipping_frames_between_replans_keeps_the_last_frame_and_reset_renders_anew():
    import numpy as np

    import scenes

    env = scenes.make("drum", image_size=32)
    obs, info = env.reset(seed=3)
    policy = scenes.expert(env)
    env.unwrapped.render_every_step = False
    frames = []
    for _ in range(25):
        obs, *_, info = env.step(policy(obs, info))
        frames.append(obs["image"])
    assert all(np.array_equal(f, frames[0]) for f in frames)  # nothing was rendered
    env.unwrapped.render_every_step = True
    obs, *_ = env.step(policy(obs, info))
    assert not np.array_equal(obs["image"], frames[0])  # the arm moved since the last frame
    env.unwrapped.render_every_step = False
    first, _ = env.reset(seed=4)
    fresh = scenes.make("drum", image_size=32).reset(seed=4)[0]
    assert np.array_equal(first["image"], fresh["image"])
