"""The closed loop (`app.episode`): what an evaluation's numbers rest on.

- Diff-Control is conditioned, at every replan, on the window it generated h steps earlier,
  and the env executes the first h actions of each window.
- The execution gap is the paper's: the last executed action of a window against the first
  action of the next, over x, y, z, in cm.
- An occluded evaluation blocks the camera the policy reads from the protocol's step on.
- `--move-duck` moves the duck 8-12 cm at the protocol's step, the same way for a seed.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from app.catalogue import PROTOCOL, EvalRequest
from app.episode import (
    Episode,
    MoveDuck,
    Occlude,
    Plan,
    PolicyDriver,
    execution_gap_cm,
)
from policy.config import PolicyConfig
from policy.registry import build_policy
from policy.runner import WindowExecutor

START = np.array([0.45, 0.0, 0.3, 0.0, 0.0, 0.0, 0.5])


def arm_policy(method: str = "diff_control", image_size: int | None = None, seed: int = 0):
    """An untrained tiny policy with the arm's 7-D actions, its statistics near the start pose
    (so that its windows stay inside the workspace)."""
    torch.manual_seed(seed)
    config = PolicyConfig(
        method=method,
        task="duck",
        action_dim=7,
        window=16,
        execution_horizon=8,
        state_dim=7,
        image_size=image_size,
        vision_width=8,
        method_options={
            "unet": {"down_dims": [16, 32], "step_embed_dim": 16},
            "num_train_timesteps": 20,
            "inference_steps": 3,
        },
    )
    policy = build_policy(config)
    values = START + 0.05 * np.random.default_rng(seed).normal(size=(64, 7))
    policy.fit_normalizers(values, values)
    return policy


class FakeArmEnv:
    """A stand-in for a scenes env: the end effector goes where it is told; it records the
    actions, and which steps rendered a frame while the camera was blocked."""

    task = "drum"

    def __init__(self, max_steps: int = 40) -> None:
        self.max_steps = max_steps
        self.instruction = "hit the drum three times"
        self.occluded = False
        self.render_every_step = True
        self.actions: list[np.ndarray] = []
        self.rendered: list[tuple[int, bool]] = []  # (step, occluded) of each rendered frame

    @property
    def unwrapped(self):
        return self

    def set_occluded(self, occluded: bool) -> None:
        self.occluded = bool(occluded)

    def observe(self):
        self.rendered.append((self.steps, self.occluded))
        pose = self.actions[-1] if self.actions else START
        return {"image": np.zeros((8, 8, 3), np.uint8), "ee_pose": np.asarray(pose, float)}

    def _obs(self, pose):
        if self.render_every_step:
            self.rendered.append((self.steps, self.occluded))
        return {"image": np.zeros((8, 8, 3), np.uint8), "ee_pose": np.asarray(pose, float)}

    def _info(self):
        return {"success": False, "sim_time": 0.1 * self.steps, "failure": ""}

    def reset(self, seed=None, options=None):  # gymnasium's signature
        self.steps = 0
        self.actions.clear()
        self.rendered.clear()
        return self._obs(START), self._info()

    def step(self, action):
        self.actions.append(np.asarray(action, float).copy())
        self.steps += 1
        truncated = self.steps >= self.max_steps
        return self._obs(action), 0.0, False, truncated, self._info()

    def close(self) -> None:
        pass


def test_diff_control_is_conditioned_on_its_own_previous_window():
    policy = arm_policy("diff_control")
    seen: list[torch.Tensor | None] = []
    sample = policy.sample

    def recording_sample(obs, num_samples=1, prev_action=None, generator=None, **kw):
        seen.append(None if prev_action is None else prev_action.clone())
        return sample(obs, num_samples, prev_action=prev_action, generator=generator, **kw)

    policy.sample = recording_sample
    env = FakeArmEnv(max_steps=40)
    plans: list[Plan] = []
    episode = Episode(
        env,
        PolicyDriver(WindowExecutor(policy, seed=0)),
        seed=3,
        observer=lambda e: plans.append(e.plan) if e.replanned else None,
    )
    result = episode.run()
    h = policy.config.execution_horizon
    assert result.steps == 40 and len(plans) == 5
    assert seen[0] is None  # the first window has no history
    for k in range(1, len(plans)):
        # The transition model read exactly the window generated h steps earlier ...
        np.testing.assert_allclose(seen[k][0].numpy(), plans[k - 1].window, rtol=0, atol=0)
        np.testing.assert_array_equal(plans[k].prev_window, plans[k - 1].window)
    # ... and the env executed the first h actions of every window, in order.
    executed = np.concatenate([p.window[:h] for p in plans])
    np.testing.assert_allclose(np.array(env.actions), executed)


class ScriptedDriver:
    """Windows known in advance: window k's x is k * 0.1 m + 0.01 m per step."""

    name = "scripted"
    reads_image = True
    reads_language = False

    def __init__(self, window: int = 8, horizon: int = 4) -> None:
        self.W, self.h = window, horizon
        self.windows: list[np.ndarray] = []

    def reset(self, env, seed):
        self.windows.clear()

    def plan(self, env_obs, info, lang, step):
        k = len(self.windows)
        w = np.tile(START, (self.W, 1))
        w[:, 0] = 0.3 + 0.1 * k + 0.01 * np.arange(self.W)
        w[:, 1] = 0.02 * k  # y moves too: the gap is over x, y, z
        self.windows.append(w)
        return Plan(actions=w[: self.h], window=w, samples=w[None], step=step)


def test_execution_gap_is_last_executed_action_against_next_first_in_cm():
    driver = ScriptedDriver(window=8, horizon=4)
    result = Episode(FakeArmEnv(max_steps=16), driver, seed=0).run()
    assert len(driver.windows) == 4
    # new[0] - prev[h - 1]: x 0.1 - 0.03 = 0.07 m, y 0.02 m -> 7.28 cm
    want = 100 * np.hypot(0.07, 0.02)
    np.testing.assert_allclose(result.execution_gaps_cm, [want] * 3, rtol=1e-9)
    prev, new = driver.windows[0], driver.windows[1]
    assert execution_gap_cm(prev, new, 4) == pytest.approx(want)
    # not the unexecuted prev[h] (6.32 cm), nor the window's end prev[-1]
    assert execution_gap_cm(prev, new, 4) != pytest.approx(100 * np.hypot(0.06, 0.02))


def test_only_the_frames_a_replan_reads_are_rendered():
    env = FakeArmEnv(max_steps=16)
    Episode(env, ScriptedDriver(window=8, horizon=4), seed=0).run()
    # reset, then the frame after each window's last action (steps 4, 8, 12, 16)
    assert [s for s, _ in env.rendered] == [0, 4, 8, 12, 16]


def test_occlusion_schedule_blocks_the_frames_between_its_steps():
    env = FakeArmEnv(max_steps=24)
    Episode(
        env,
        ScriptedDriver(window=8, horizon=4),
        seed=0,
        perturbations=[Occlude(start=6, stop=14)],
        render_every_step=True,
    ).run()
    seen = dict(env.rendered)  # the frame each step ends with (a re-render replaces it)
    assert sorted(seen) == list(range(25))
    assert [s for s, occluded in seen.items() if occluded] == list(range(6, 14))


@pytest.fixture(scope="module")
def duck_results():
    """One occluded and one duck-moved evaluation trial through `evaluate_task`, with an
    executor that records every image it was given and the step it was given at."""
    from app.rollout import evaluate_task

    class Recording(WindowExecutor):
        def act(self, obs, num_samples=1, denoising_steps=None):
            self.images.append(obs["image"].copy())
            return super().act(obs, num_samples, denoising_steps)

    out = {}
    for name, request in {
        "plain": EvalRequest(trials=1, progress=False),
        "occluded": EvalRequest(trials=1, occlude=True, progress=False),
        "moved": EvalRequest(trials=2, move_duck=True, progress=False),
    }.items():
        ex = Recording(arm_policy("diff_control", image_size=32), seed=0)
        ex.images = []
        metrics = evaluate_task(ex, "duck", request, image_size=32)
        out[name] = (metrics, ex.images)
    return out


def test_an_occluded_evaluation_blocks_the_camera_the_policy_reads(duck_results):
    _, plain = duck_results["plain"]
    metrics, occluded = duck_results["occluded"]
    assert metrics["occluded_from_step"] == PROTOCOL.occlude_from_step
    h = 8
    first_blind = -(-PROTOCOL.occlude_from_step // h)  # the first replan after the step
    # Before: the policy sees what an unoccluded run sees; after: only the board, whose
    # shading alone changes while the arm moves.
    for k in range(first_blind):
        np.testing.assert_array_equal(occluded[k], plain[k])
    board = occluded[first_blind].astype(int)
    assert min(len(occluded), len(plain)) > first_blind + 1
    for k in range(first_blind, len(occluded)):
        assert np.abs(occluded[k].astype(int) - board).mean() < 6
    for k in range(first_blind, min(len(occluded), len(plain))):
        assert np.abs(plain[k].astype(int) - board).mean() > 20


def test_move_duck_evaluation_moves_it_8_to_12_cm_once_per_trial(duck_results):
    metrics, _ = duck_results["moved"]
    assert metrics["duck_moved_at_step"] == PROTOCOL.move_duck_at_step
    moves = metrics["duck_moves_cm"]
    low, high = PROTOCOL.move_duck_offset_cm
    assert len(moves) == 2 and all(low <= m <= high for m in moves)


def test_move_duck_moves_the_duck_in_the_water_at_its_step():
    import scenes

    env = scenes.make("duck", camera=False)
    try:
        track: dict[int, np.ndarray] = {}

        def run(seed: int) -> dict[int, np.ndarray]:
            track.clear()
            episode = Episode(
                env,
                PolicyDriver(WindowExecutor(arm_policy("diffusion_policy"), seed=0)),
                seed=seed,
                perturbations=[MoveDuck(at=20)],
                observer=lambda e: track.__setitem__(e.step, e.info["duck_pos"].copy()),
            )
            while episode.steps < 22:
                episode.step()
            return dict(track)

        a = run(10_000)
        # info is measured at the end of a step's physics: the move after step 20 shows at 21
        jump = 100 * np.linalg.norm((a[21] - a[20])[:2])
        drift = 100 * np.linalg.norm((a[19] - a[18])[:2])
        assert 7.0 <= jump <= 13.0 and drift < 1.0
        # the same seed moves it the same way; another seed elsewhere
        np.testing.assert_allclose(run(10_000)[21], a[21])
        assert np.linalg.norm(run(10_001)[21] - a[21]) > 0.01
    finally:
        env.close()


def test_eval_flags_reach_the_evaluation(monkeypatch, capsys):
    import app.checkpoints
    import app.rollout
    from app.cli import main

    seen = []
    monkeypatch.setattr(app.checkpoints, "load_executor", lambda *a, **k: object())
    monkeypatch.setattr(
        app.rollout, "evaluate_task", lambda ex, task, request: seen.append(request) or {}
    )
    argv = ["eval", "--task", "duck", "--method", "diff_control", "--json"]
    assert main([*argv, "--move-duck", "--denoising-steps", "4"]) == 0
    assert main([*argv, "--occlude"]) == 0
    assert seen[0].move_duck and not seen[0].occlude and seen[0].denoising_steps == 4
    assert seen[1].occlude and not seen[1].move_duck
    # --move-duck is the duck's; the old --steps names its new flag
    assert main(["eval", "--task", "drum", "--method", "diff_control", "--move-duck"]) == 2
    assert main([*argv, "--steps", "4"]) == 2
    assert "--denoising-steps" in capsys.readouterr().err
