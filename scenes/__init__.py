"""MuJoCo-only: the task worlds, their physics, the controller, scripted experts.

This package never imports torch; what it exchanges with `policy` is numpy arrays.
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

__all__ = ["TASKS", "TaskConfig", "expert", "make", "task_config"]


def make(task: str, image_size: int = 96, **options: Any) -> gymnasium.Env:
    """A gymnasium.Env for "duck" or "drum".

    Args:
        task: "duck" (Duck Scoop) or "drum" (Drum Beats).
        image_size: side of the square camera image (96 by default, 224 as in the paper).
        **options: `camera=False` skips rendering (all-zero images);
            `render_mode="rgb_array"` makes `env.render()` return the camera image;
            drum only: `target_hits=N` asks for N strikes (1-5, default 3) in every episode.
    """
    if task == "duck":
        from scenes.duck import DuckEnv

        env_cls = DuckEnv
    elif task == "drum":
        from scenes.drum import DrumEnv

        env_cls = DrumEnv
    else:
        raise SceneError(f"Unknown task {task!r}; expected one of {', '.join(TASKS)}.")
    allowed = {"camera", "render_mode"} | ({"target_hits"} if task == "drum" else set())
    unknown = set(options) - allowed
    if unknown:
        raise SceneError(
            f"Unknown option(s) {', '.join(sorted(unknown))} for scenes.make; "
            f"expected {', '.join(sorted(allowed))}."
        )
    return env_cls(image_size=image_size, **options)
