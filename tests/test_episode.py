"""The closed loop (`app.episode`): what an evaluation's numbers rest on.

- Diff-Control is conditioned, at every replan, on the window it generated h steps earlier,
  and the env executes the first h actions of each window.
- The execution gap is the paper's: the last executed action of a window against the first
  action of the next, over x, y, z, in cm.
- An occluded evaluation blocks the camera the policy reads from the protocol's step on.
- `--move-duck` moves the duck 8-12 cm at the protocol's step, the same way for a seed.
- Asynchronous replanning: a window requested every h steps, conditioned on the window being
  executed, arrives d steps later and takes over at its action d (the d actions run meanwhile
  came from the previous window and are never run again); later than the current window
  lasts, the arm holds and the window counts as late; with d = 0 it is the synchronous
  episode; in real time the world never waits for the sample.
"""

from __future__ import annotations

from concurrent.futures import Future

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


def recording(policy) -> list:
    """Make `policy.sample` record the previous window each call was conditioned on."""
    seen: list[np.ndarray | None] = []
    sample = policy.sample

    def recording_sample(obs, num_samples=1, prev_action=None, generator=None, **kw):
        seen.append(None if prev_action is None else prev_action[0].clone().numpy())
        return sample(obs, num_samples, prev_action=prev_action, generator=generator, **kw)

    policy.sample = recording_sample
    return seen


def run_async(max_steps: int, delay_steps: int | None, executor=None, observer=None):
    """An asynchronous episode of the tiny Diff-Control; (env, replans, episode, seen)."""
    policy = arm_policy("diff_control")
    seen = recording(policy)
    env = FakeArmEnv(max_steps=max_steps)
    plans: list[Plan] = []

    def observe(event):
        if event.replanned:
            plans.append(event.plan)
        if observer is not None:
            observer(event)

    episode = Episode(
        env,
        PolicyDriver(executor(policy) if executor else WindowExecutor(policy, seed=0)),
        seed=3,
        observer=observe,
        asynchronous=True,
        delay_steps=delay_steps,
    )
    episode.run()
    return env, plans, episode, seen


def executed_from(plans: list[Plan], steps: int) -> np.ndarray:
    """What the arm should have run: at each step the newest window that has taken over
    (at plan.step + plan.delay_steps), at its own index, or its last action once it ran out."""
    out = []
    for t in range(steps):
        plan = [p for p in plans if p.step + p.delay_steps <= t][-1]
        out.append(plan.window[min(t - plan.step, len(plan.window) - 1)])
    return np.array(out)


def test_async_replanning_with_no_delay_is_the_synchronous_episode():
    runs = []
    for asynchronous in (False, True):
        env = FakeArmEnv(max_steps=40)
        ex = WindowExecutor(arm_policy("diff_control"), seed=0)
        result = Episode(
            env, PolicyDriver(ex), seed=3, asynchronous=asynchronous, delay_steps=0
        ).run()
        runs.append((np.array(env.actions), result.execution_gaps_cm))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_allclose(runs[0][1], runs[1][1], rtol=1e-6)
    assert len(runs[1][1]) == 4


def test_async_replanning_freezes_the_delay_and_conditions_on_the_executing_window():
    d, h = 3, 8
    env, plans, episode, seen = run_async(max_steps=40, delay_steps=d)
    # requested at the synchronous replan steps, from their observations ...
    assert [p.step for p in plans] == [0, 8, 16, 24, 32]
    assert [p.delay_steps for p in plans] == [0, d, d, d, d]
    # ... each conditioned on the window being executed when it was requested
    assert seen[0] is None
    for k in range(1, len(plans)):
        np.testing.assert_array_equal(seen[k], plans[k - 1].window)
        np.testing.assert_array_equal(plans[k].prev_window, plans[k - 1].window)
    actions = np.array(env.actions)
    np.testing.assert_allclose(actions, executed_from(plans, 40))
    for k in range(1, len(plans)):
        start = plans[k].step
        # the d steps of the delay ran the previous window's actions h .. h + d - 1 ...
        np.testing.assert_allclose(actions[start : start + d], plans[k - 1].window[h : h + d])
        # ... and the new window took over at its action d: its first d are never run
        np.testing.assert_allclose(actions[start + d], plans[k].window[d])
        for a in plans[k].window[:d]:
            assert not np.any(np.all(np.isclose(actions, a, atol=1e-7), axis=1))
    # the gap is the executed transition: prev[h + d - 1] against new[d]
    want = 100 * np.linalg.norm(plans[2].window[d, :3] - plans[1].window[h + d - 1, :3])
    assert episode.execution_gaps_cm[1] == pytest.approx(want, rel=1e-5)
    assert episode.late_windows == 0 and episode.result().late_windows == 0


def test_a_window_later_than_the_current_one_lasts_is_late_and_the_arm_holds():
    d = 10  # W - h = 8 steps of the current window are left at a request
    env, plans, episode, _ = run_async(max_steps=40, delay_steps=d)
    actions = np.array(env.actions)
    # window 0 runs out after step 15; steps 16 and 17 hold its last action
    np.testing.assert_allclose(actions[16:18], np.stack([plans[0].window[-1]] * 2))
    assert plans[1].step == 8 and plans[1].delay_steps == d and plans[1].late_steps == 2
    # the next request waits for that arrival (one window in flight), at step 18
    assert plans[2].step == 18
    np.testing.assert_allclose(actions, executed_from(plans, 40))
    assert episode.late_windows == sum(p.late for p in plans) >= 2


def test_in_real_time_the_world_never_waits_for_the_sample():
    """delay_steps=None: a window takes over at the first step at which its sample is done.
    The fake worker finishes each sample only when the episode has gone K steps further."""
    K = 5
    gates: list[tuple[int, Future, np.ndarray]] = []

    class Gated(WindowExecutor):
        def submit(self, obs, num_samples=1, prev_window=None, denoising_steps=None):
            future: Future = Future()
            future.latency_ms = lambda: 123.0
            samples = self.sample(obs, num_samples, prev_window, denoising_steps)
            gates.append((self.steps_now, future, samples))
            return future

    executor = None

    def make(policy):
        nonlocal executor
        executor = Gated(policy, seed=0)
        executor.steps_now = 0
        return executor

    def release(event):
        executor.steps_now = event.step
        for requested, future, samples in gates:
            if not future.done() and event.step - requested >= K:
                future.set_result(samples)

    env, plans, episode, seen = run_async(40, None, executor=make, observer=release)
    assert len(env.actions) == 40  # the world went on while every sample was pending
    assert [p.delay_steps for p in plans[1:]] == [K] * (len(plans) - 1)
    assert [p.step for p in plans] == [0, 8, 16, 24, 32]
    np.testing.assert_allclose(np.array(env.actions), executed_from(plans, 40))
    assert plans[1].latency_ms == 123.0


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

        def run(seed: int, move: bool = True) -> dict[int, np.ndarray]:
            track.clear()
            episode = Episode(
                env,
                PolicyDriver(WindowExecutor(arm_policy("diffusion_policy"), seed=0)),
                seed=seed,
                perturbations=[MoveDuck(at=20)] if move else [],
                observer=lambda e: track.__setitem__(e.step, e.info["duck_pos"].copy()),
            )
            while episode.steps < 22:
                episode.step()
            return dict(track)

        a = run(10_000)
        still = run(10_000, move=False)  # the same episode without the move
        # info is measured at the end of a step's physics: the move after step 20 shows at 21,
        # and nothing but the move parts the two episodes (the water and the arm's wake move the
        # duck too, by an amount that differs between CPUs, so it is compared, not bounded)
        np.testing.assert_allclose(a[20], still[20])
        moved = 100 * np.linalg.norm((a[21] - still[21])[:2])
        assert 7.0 <= moved <= 13.0, moved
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


def test_eval_fast_and_async_flags(monkeypatch, capsys):
    import app.checkpoints
    import app.rollout
    from app.cli import main

    loads, seen = [], []

    class Loaded:
        config = arm_policy().config
        sampler = object()

    def fake_load(*args, **kwargs):
        loads.append(kwargs)
        return Loaded()

    monkeypatch.setattr(app.checkpoints, "load_executor", fake_load)
    monkeypatch.setattr(
        app.rollout, "evaluate_task", lambda ex, task, request: seen.append(request) or {}
    )
    argv = ["eval", "--task", "drum", "--method", "diff_control", "--json"]
    assert main(argv) == 0  # the default: synchronous, eager (Table II's protocol)
    assert not loads[0]["fast"] and not seen[0].asynchronous and seen[0].delay_steps is None
    assert main([*argv, "--fast", "--async", "--delay-steps", "3"]) == 0
    assert loads[1]["fast"] and seen[1].asynchronous and seen[1].delay_steps == 3
    assert '"sampler": "eager"' in capsys.readouterr().out.splitlines()[-1]
    for bad, says in (
        (["--delay-steps", "3"], "goes with --async"),
        (["--async", "--delay-steps", "-1"], "0 or more"),
        (["--async", "--delay-steps", "16"], "below the window (16 steps)"),
        (["--async", "--video", "out"], "--video records synchronous"),
    ):
        assert main([*argv, *bad]) == 2
        assert says in capsys.readouterr().err
    assert main(["eval", "--task", "cosine", "--method", "diff_control", "--async"]) == 2
    assert "not cosine" in capsys.readouterr().err


def test_eval_no_history_reaches_the_executor_and_is_refused_where_there_is_none(
    monkeypatch, capsys
):
    import app.checkpoints
    import app.rollout
    from app.cli import main

    loads = []

    class Loaded:
        config = arm_policy().config

    def fake_load(*args, **kwargs):
        loads.append(kwargs)
        return Loaded()

    monkeypatch.setattr(app.checkpoints, "load_executor", fake_load)
    monkeypatch.setattr(app.rollout, "evaluate_task", lambda ex, task, request: {})
    argv = ["eval", "--task", "duck", "--method", "diff_control", "--json"]
    assert main(argv) == 0 and loads[-1]["history"] is True
    assert main([*argv, "--no-history"]) == 0 and loads[-1]["history"] is False
    assert '"history": "off"' in capsys.readouterr().out.splitlines()[-1]
    assert main(["eval", "--task", "duck", "--method", "image_bc", "--no-history"]) == 2
    assert "image_bc reads no previous window" in capsys.readouterr().err
    assert main(["eval", "--task", "cosine", "--method", "diff_control", "--no-history"]) == 2
    assert "not cosine" in capsys.readouterr().err


def test_an_asynchronous_evaluation_reports_its_delay_and_late_windows():
    """Through `evaluate_task` on the duck, the delay given, then measured."""
    import math

    from app.rollout import evaluate_task

    given = evaluate_task(
        WindowExecutor(arm_policy("diff_control", image_size=32), seed=0),
        "duck",
        EvalRequest(trials=1, progress=False, asynchronous=True, delay_steps=3),
        image_size=32,
    )
    assert given["replanning"] == "asynchronous" and given["delay_steps"] == 3
    assert given["delay_measured_ms"] is None and given["late_windows"] == 0
    assert given["trials"] == 1 and len(given["seeds"]) == 1
    late = evaluate_task(
        WindowExecutor(arm_policy("diff_control", image_size=32), seed=0),
        "duck",
        EvalRequest(trials=1, progress=False, asynchronous=True, delay_steps=12),
        image_size=32,
    )
    assert late["late_windows"] > 0  # 12 > W - h = 8 steps: every window after the first
    measured = evaluate_task(
        WindowExecutor(arm_policy("diff_control", image_size=32), seed=0),
        "duck",
        EvalRequest(trials=1, progress=False, asynchronous=True),
        image_size=32,
    )
    ms = measured["delay_measured_ms"]
    assert ms > 0 and measured["delay_steps"] == math.ceil(ms / 100.0 - 1e-6)
