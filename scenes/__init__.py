"""MuJoCo-only: the task worlds, their physics, the controller, scripted experts.

This package never imports torch; what it exchanges with `policy` is numpy arrays.

The two task envs are registered with gymnasium ("diffcontrol/DuckScoop-v0",
"diffcontrol/DrumBeats-v0"), and `make` builds them through `gymnasium.make`, so they come
wrapped as any gymnasium env is: reset before the first step (order enforcing), the passive
env checker, and the time limit. Attributes of the task itself are on `env.unwrapped`.
"""

from __future__ import annotations

import os
from typing import Any

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    # Offscreen rendering on a machine without a display; must be set before mujoco loads.
    os.environ["MUJOCO_GL"] = "egl"

import gymnasium

from scenes.config import TASKS, TaskConfig, task_config
from scenes.errors import SceneError
from scenes.experts import expert

__all__ = ["ENV_IDS", "TASKS", "TaskConfig", "expert", "make", "task_config"]

# task -> gymnasium id, and the class behind it
ENV_IDS = {"duck": "diffcontrol/DuckScoop-v0", "drum": "diffcontrol/DrumBeats-v0"}
_ENTRY_POINTS = {"duck": "scenes.duck:DuckEnv", "drum": "scenes.drum:DrumEnv"}

for _task, _env_id in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(
            _env_id,
            entry_point=_ENTRY_POINTS[_task],
            max_episode_steps=task_config(_task).max_episode_steps,
        )


def make(task: str, image_size: int = 96, **options: Any) -> gymnasium.Env:
    """A gymnasium.Env for "duck" or "drum", as `gymnasium.make(ENV_IDS[task])` builds it.

    Args:
        task: "duck" (Duck Scoop) or "drum" (Drum Beats).
        image_size: side of the square camera image (96 by default, 224 as in the paper).
        **options: `camera=False` skips rendering (all-zero images);
            `render_mode="rgb_array"` makes `env.render()` return the camera image;
            drum only: `target_hits=N` asks for N strikes (1-5, default 3) in every episode,
            `phrasings="held_out"` draws instructions from the phrasings no demonstration uses.
    """
    if task not in ENV_IDS:
        raise SceneError(f"Unknown task {task!r}; expected one of {', '.join(TASKS)}.")
    allowed = {"camera", "render_mode"} | (
        {"target_hits", "phrasings"} if task == "drum" else set()
    )
    unknown = set(options) - allowed
    if unknown:
        raise SceneError(
            f"Unknown option(s) {', '.join(sorted(unknown))} for scenes.make; "
            f"expected {', '.join(sorted(allowed))}."
        )
    return gymnasium.make(ENV_IDS[task], image_size=image_size, **options)
