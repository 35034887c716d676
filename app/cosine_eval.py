"""The toy cosine experiment (the paper's Fig. 2): metrics and the figure's data.

Test states lie away from the turning points, half on the falling branch and half on the
rising one. Each policy is given the observation y_t and, as its history, the window a policy
that followed the curve would have generated h steps earlier; stateless methods ignore it.
"""

from __future__ import annotations

import numpy as np

from policy.runner import WindowExecutor
from scenes import cosine


def sample_at(
    executor: WindowExecutor,
    phase: float,
    num_samples: int,
    denoising_steps: int | None = None,
) -> np.ndarray:
    """(N, W, 1) windows sampled at the state y = cos(phase) with the true history."""
    obs = {"state": np.array([cosine.curve(phase)], dtype=np.float32)}
    prev = cosine.previous_window(phase)
    return executor.sample(
        obs, num_samples=num_samples, prev_window=prev, denoising_steps=denoising_steps
    )


def evaluate(
    executor: WindowExecutor,
    num_states: int = 16,
    num_samples: int = 20,
    rollout_starts: int = 4,
    rollout_periods: int = 3,
    seed: int = 0,
    denoising_steps: int | None = None,
) -> dict[str, float]:
    """correct_mode_rate, mode_split, rmse and rollout_rmse for one policy."""
    executor.reset(seed=seed)
    correct, minority, sq_err = [], [], []
    for phase in cosine.eval_phases(num_states):
        windows = sample_at(executor, float(phase), num_samples, denoising_steps)
        y_now = float(cosine.curve(phase))
        dirs = cosine.direction(windows, y_now)
        truth = cosine.true_direction(float(phase))
        correct.append(float(np.mean(dirs == truth)))
        up = float(np.mean(dirs == 1))
        minority.append(min(up, 1.0 - up))
        target = cosine.true_window(float(phase), windows.shape[1])
        sq_err.append(float(np.mean((windows - target[None]) ** 2)))
    rollouts = [
        rollout(executor, float(p), rollout_periods, seed=seed + i, denoising_steps=denoising_steps)
        for i, p in enumerate(np.linspace(0.3, 2 * np.pi - 0.3, rollout_starts))
    ]
    rollout_sq = [float(np.mean((traj - truth) ** 2)) for traj, truth in rollouts]
    return {
        "correct_mode_rate": float(np.mean(correct)),
        "mode_split": float(np.mean(minority)),
        "rmse": float(np.sqrt(np.mean(sq_err))),
        "rollout_rmse": float(np.sqrt(np.mean(rollout_sq))),
        "num_states": num_states,
        "num_samples": num_samples,
        "rollout_steps": rollout_periods * cosine.PERIOD_STEPS,
    }


def rollout(
    executor: WindowExecutor,
    phase0: float,
    periods: int,
    seed: int = 0,
    denoising_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop from y = cos(phase0) with the true history: the policy's values replace the
    state after every executed action. Returns (generated, true) arrays of shape (T,)."""
    steps = periods * cosine.PERIOD_STEPS
    executor.reset(prev_window=cosine.previous_window(phase0), seed=seed)
    y = float(cosine.curve(phase0))
    generated: list[float] = []
    while len(generated) < steps:
        actions = executor.act(
            {"state": np.array([y], dtype=np.float32)}, denoising_steps=denoising_steps
        )
        for a in actions[:, 0]:
            generated.append(float(a))
            y = float(a)
    traj = np.array(generated[:steps])
    truth = cosine.curve(phase0 + cosine.PHASE_STEP * (np.arange(steps) + 1))
    return traj, truth
