"""The toy cosine task of the paper's Fig. 2, in numpy.

A point moves along y = amplitude * cos(phase), the phase advancing by `PHASE_STEP` per step.
The observation is the current value y_t alone, and the action window is the next W values
[y_{t+1}, ..., y_{t+W}]. Away from the turning points every y_t is passed twice per period,
once going down and once going up, so a single observation cannot tell the direction: a
stateless policy must put half its samples on each branch. The previous window, which ends in
the future the policy had already planned, carries the direction.

Conventions shared with the robot tasks: the action at row t is the command issued at step t
(here the next value, y_{t+1}), so window t is actions[t : t + W] and the previous window,
generated h steps earlier, is actions[t - h : t - h + W].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PERIOD_STEPS = 60
PHASE_STEP = 2 * np.pi / PERIOD_STEPS


@dataclass(frozen=True)
class CosineConfig:
    """Defaults of the toy.

    Attributes:
        window: W, values per action window.
        execution_horizon: h, values executed before replanning.
        episode_steps: length of each training trajectory (two periods).
        random_amplitude: draw the amplitude from [0.5, 1] per episode instead of 1.
    """

    window: int = 24
    execution_horizon: int = 12
    episode_steps: int = 2 * PERIOD_STEPS
    random_amplitude: bool = False


def curve(phase: np.ndarray | float, amplitude: float = 1.0) -> np.ndarray:
    return amplitude * np.cos(phase)


def episodes(
    num_episodes: int, seed: int = 0, config: CosineConfig = CosineConfig()
) -> dict[str, np.ndarray]:
    """Training trajectories in the replay-buffer layout.

    Returns a dict with `state` (N, 1) y_t, `action` (N, 1) y_{t+1}, `phase` (N,), and
    `episode_ends` (E,): the cumulative lengths, as in Diffusion Policy's replay buffer. Each
    episode carries `config.window` extra steps so that every window inside it is complete.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes should be at least 1. Got {num_episodes}.")
    rng = np.random.default_rng(seed)
    length = config.episode_steps + config.window
    states, actions, phases = [], [], []
    for _ in range(num_episodes):
        phi0 = rng.uniform(0, 2 * np.pi)
        amp = rng.uniform(0.5, 1.0) if config.random_amplitude else 1.0
        phi = phi0 + PHASE_STEP * np.arange(length + 1)
        y = curve(phi, amp)
        states.append(y[:-1, None])
        actions.append(y[1:, None])
        phases.append(phi[:-1])
    ends = np.cumsum([length] * num_episodes)
    return {
        "state": np.concatenate(states).astype(np.float32),
        "action": np.concatenate(actions).astype(np.float32),
        "phase": np.concatenate(phases),
        "episode_ends": ends.astype(np.int64),
    }


def true_window(phase: float, window: int, amplitude: float = 1.0, offset: int = 0) -> np.ndarray:
    """(W, 1) the values commanded at steps offset .. offset+W-1 from the state at `phase`:
    y_{t+offset+1}, ..., y_{t+offset+W}."""
    k = np.arange(window) + offset + 1
    return curve(phase + PHASE_STEP * k, amplitude)[:, None].astype(np.float32)


def previous_window(
    phase: float, config: CosineConfig = CosineConfig(), amplitude: float = 1.0
) -> np.ndarray:
    """(W, 1) the window a policy that followed the curve generated h steps before `phase`."""
    return true_window(phase, config.window, amplitude, offset=-config.execution_horizon)


def eval_phases(count: int = 16) -> np.ndarray:
    """Phases away from the turning points (0 and pi), half on the falling branch and half on
    the rising one, where the direction over the next steps is unambiguous."""
    half = count // 2
    falling = np.linspace(0.2 * np.pi, 0.8 * np.pi, half)
    return np.concatenate([falling, falling + np.pi])


DIRECTION_STEPS = 6


def direction(window: np.ndarray, y_now: float) -> np.ndarray:
    """+1 (rising) or -1 (falling) for windows (..., W, 1) starting from the value y_now,
    judged on the mean of their first `DIRECTION_STEPS` values."""
    head = window[..., :DIRECTION_STEPS, 0].mean(axis=-1)
    return np.where(head >= y_now, 1, -1)


def true_direction(phase: float) -> int:
    return int(direction(true_window(phase, DIRECTION_STEPS), float(curve(phase)))[()])
