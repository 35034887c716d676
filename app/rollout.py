"""Closed-loop rollouts of a policy in the simulated tasks, and their metrics.

One episode: reset the env with a fixed seed, embed its instruction, and repeat: the policy
produces a window from the camera image, the end-effector pose and the instruction, the first h
actions are executed, then it replans. The execution gap of a replan (the paper's measure of
smoothness) is the distance between the tail of the window just executed and the head of the
next one, in cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from app.observation import policy_obs

# Occlusion experiment (Fig. 7 right): the camera is blocked from this control step on (2 s in,
# once the arm is on its way and before it reaches the duck).
OCCLUDE_FROM_STEP = 20


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    duration_s: float
    failure: str
    steps: int
    instruction: str
    execution_gaps_cm: list[float] = field(default_factory=list)
    progress: dict = field(default_factory=dict)


def run_episode(
    env,
    executor,
    seed: int,
    encoder=None,
    instruction: str | None = None,
    occlude_from: int | None = None,
    num_samples: int = 1,
    on_replan=None,
) -> EpisodeResult:
    """Roll `executor` (a policy.runner.WindowExecutor) out in `env` for one episode.

    With `num_samples` > 1 every replan samples that many windows and executes the first (all
    are in `executor.last_samples`, as the demo draws them). `on_replan(obs, prev_window,
    info)`, if given, is called after each replan with the policy observation, the window that
    conditioned it (None at the first) and the env's latest info."""
    obs, info = env.reset(seed=seed)
    env.unwrapped.set_occluded(False)
    text = instruction or env.unwrapped.instruction
    lang = None
    if executor.config.lang_dim is not None:
        if encoder is None:
            from policy.language import get_text_encoder

            encoder = get_text_encoder()
        lang = encoder.encode([text])[0]
    executor.reset(seed=seed)
    gaps: list[float] = []
    tail = None
    steps = 0
    done = False
    while not done:
        pobs = policy_obs(obs, lang)
        prev = executor.prev_window
        actions = executor.act(pobs, num_samples=num_samples)
        if on_replan is not None:
            on_replan(pobs, prev, info)
        if tail is not None:
            gaps.append(float(np.linalg.norm(actions[0, :3] - tail[:3]) * 100.0))
        for k, action in enumerate(actions):
            # Only the frame after the window's last action is read (by the next replan).
            env.unwrapped.render_every_step = k == len(actions) - 1
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            if occlude_from is not None and steps == occlude_from:
                env.unwrapped.set_occluded(True)
            if terminated or truncated:
                done = True
                break
        tail = actions[-1]
    env.unwrapped.render_every_step = True
    progress = {}
    if "hits" in info:
        progress["hits"] = int(info["hits"])
    if "duck_height" in info:
        progress["duck_height"] = round(float(info["duck_height"]), 4)
    return EpisodeResult(
        seed=seed,
        success=bool(info["success"]),
        duration_s=float(info["sim_time"]),
        failure=str(info.get("failure", "")),
        steps=steps,
        instruction=text,
        execution_gaps_cm=gaps,
        progress=progress,
    )


def summarize(results: list[EpisodeResult]) -> dict:
    """success_rate, duration_mean/se (s, over all trials), execution_gap_mean/se (cm, over
    every replan of every trial), and the failure reasons."""
    durations = np.array([r.duration_s for r in results])
    gaps = np.array([g for r in results for g in r.execution_gaps_cm])
    failures: dict[str, int] = {}
    for r in results:
        if not r.success:
            failures[r.failure or "unknown"] = failures.get(r.failure or "unknown", 0) + 1
    return {
        "success_rate": float(np.mean([r.success for r in results])),
        "trials": len(results),
        "duration_mean": float(durations.mean()),
        "duration_se": _se(durations),
        "execution_gap_mean": float(gaps.mean()) if len(gaps) else float("nan"),
        "execution_gap_se": _se(gaps),
        "failures": failures,
        "seeds": [r.seed for r in results],
        # the task's own progress at the end of each trial (hits on the drum, the duck's
        # height above the water in m)
        "final_progress": [r.progress for r in results],
    }


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def evaluate_task(
    executor,
    task: str,
    trials: int = 25,
    seed: int = 0,
    occlude: bool = False,
    instruction: str | None = None,
    image_size: int | None = None,
    progress: bool = True,
) -> dict:
    """Metrics over `trials` episodes with seeds seed, seed + 1, ...

    Evaluation seeds start at 10_000 + seed so that they never coincide with the seeds the
    training demonstrations were collected with (0 .. episodes - 1 by default).
    """
    import scenes

    size = image_size or executor.config.image_size or 96
    env = scenes.make(task, image_size=size)
    results = []
    try:
        for i in tqdm(
            range(trials), desc=f"eval {executor.method} on {task}", disable=not progress
        ):
            results.append(
                run_episode(
                    env,
                    executor,
                    seed=10_000 + seed + i,
                    instruction=instruction,
                    occlude_from=OCCLUDE_FROM_STEP if occlude else None,
                )
            )
    finally:
        env.close()
    metrics = summarize(results)
    metrics["occluded_from_step"] = OCCLUDE_FROM_STEP if occlude else None
    return metrics
