"""Simulation rows of `diffcontrol bench`: how fast the duck and drum scenes run here.

Per task: environment steps per second with the camera off and with the 96 x 96 policy
camera, the resulting multiple of real time (one step is 0.1 s of simulated time), and the
seconds it takes to record one expert demonstration with images (what `collect` does).
Numbers only; nothing here asserts on time.
"""

from __future__ import annotations

import time


def _steps_per_second(env, steps: int) -> float:
    obs, _ = env.reset(seed=0)
    hold = obs["ee_pose"].copy()
    env.step(hold)  # warm-up (the first render creates the GL context)
    start = time.perf_counter()
    for k in range(steps):
        target = hold.copy()
        target[0] += 0.03 * ((k % 10) - 5) / 5  # keep the arm and the IK busy
        env.step(target)
    return steps / (time.perf_counter() - start)


def simulation_rows(quick: bool = False) -> list[dict]:
    """Rows `{"name", "value", "unit"}` for both tasks; `quick` measures fewer steps."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    import scenes
    from scenes.dataset import record_episode

    steps = 20 if quick else 100
    demos = 1 if quick else 3
    rows: list[dict] = []
    for task in ("duck", "drum"):
        dt = scenes.task_config(task).control_dt
        env = scenes.make(task, camera=False)
        rate = _steps_per_second(env, steps)
        env.close()
        rows.append(
            {"name": f"{task} env steps/s, camera off", "value": round(rate, 1), "unit": "steps/s"}
        )
        rows.append(
            {
                "name": f"{task} simulation speed, camera off",
                "value": round(rate * dt, 1),
                "unit": "x real time",
            }
        )
        env = scenes.make(task, image_size=96)
        rate = _steps_per_second(env, steps)
        rows.append(
            {
                "name": f"{task} env steps/s, 96x96 camera",
                "value": round(rate, 1),
                "unit": "steps/s",
            }
        )
        rows.append(
            {
                "name": f"{task} simulation speed, 96x96 camera",
                "value": round(rate * dt, 1),
                "unit": "x real time",
            }
        )
        policy = scenes.expert(env)
        start = time.perf_counter()
        for seed in range(demos):
            record_episode(env, policy, seed)
        rows.append(
            {
                "name": f"{task} seconds per expert demonstration (96x96)",
                "value": round((time.perf_counter() - start) / demos, 2),
                "unit": "s",
            }
        )
        env.close()
    return rows
