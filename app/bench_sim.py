"""Simulation rows of `diffcontrol bench`: how fast the duck and drum scenes run here.

Per task: environment steps per second with the camera off and with the 96 x 96 policy
camera, the resulting multiple of real time (one step is 0.1 s of simulated time), and the
seconds it takes to record one expert demonstration with images (what `collect` does).
Numbers only; nothing here asserts on time.
"""

from __future__ import annotations

import time


class _Wiggle:
    """A driver that keeps the arm and the IK busy: x swings +-3 cm around the start pose."""

    name = "wiggle"
    reads_image = True
    reads_language = False

    def reset(self, env, seed: int) -> None:
        self.hold = None

    def plan(self, env_obs, info, lang, step):
        from app.episode import Plan

        if self.hold is None:
            self.hold = env_obs["ee_pose"].copy()
        target = self.hold.copy()
        if step > 0:  # step 0 is the warm-up
            target[0] += 0.03 * (((step - 1) % 10) - 5) / 5
        return Plan(actions=target[None], step=step)


def _steps_per_second(env, steps: int) -> float:
    from app.episode import Episode

    episode = Episode(env, _Wiggle(), seed=0, render_every_step=True)
    episode.step()  # warm-up (the first render creates the GL context)
    start = time.perf_counter()
    done = 0
    while done < steps and not episode.done:
        episode.step()
        done += 1
    return done / (time.perf_counter() - start)


def simulation_rows(quick: bool = False) -> list[dict]:
    """Rows `{"name", "value", "unit"}` for both tasks; `quick` measures fewer steps."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    import scenes
    from app.catalogue import task_names
    from scenes.dataset import record_episode

    steps = 20 if quick else 100
    demos = 1 if quick else 3
    rows: list[dict] = []
    for task in task_names(simulated=True):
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
