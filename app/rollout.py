"""Closed-loop evaluation of a policy in the simulated tasks, and its metrics.

Each trial is one `app.episode.Episode` (seeded reset, the instruction's embedding, a window
every h steps, the execution gap at every replan); the seeds and the perturbations come from
the task's `app.catalogue.EvalProtocol`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from app.catalogue import EvalRequest, task
from app.episode import EpisodeResult, PolicyDriver, SamplerSettings, run_episodes

__all__ = ["EpisodeResult", "evaluate_task", "summarize"]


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
        # each trial's outcome, in the order of `seeds` (scripts/paired.py pairs two runs)
        "successes": [bool(r.success) for r in results],
        # the task's own progress at the end of each trial (hits on the drum, the duck's
        # height above the water in m)
        "final_progress": [r.progress for r in results],
    }


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def measure_delay_steps(executor, make_env, seed: int, request: EvalRequest) -> tuple[int, float]:
    """(delay in control steps, median sampling ms): one window sampled for the first
    trial's first observation once to warm up, then 5 times timed; the delay is the median
    over the env's control period, rounded up. What this machine's load makes of a window is
    then fixed for every trial (pass `delay_steps` to repeat a run exactly)."""
    from app.observation import policy_obs

    env = make_env()
    try:
        obs, _ = env.reset(seed=seed)
        dt = float(env.unwrapped.control_dt)
        lang = None
        if executor.config.lang_dim is not None:
            from policy.language import get_text_encoder

            lang = get_text_encoder().encode([env.unwrapped.instruction])[0]
        pobs = policy_obs(obs, lang)
    finally:
        env.close()
    times = []
    for k in range(6):
        start = time.perf_counter()
        executor.sample(pobs, 1, denoising_steps=request.denoising_steps)
        if k:
            times.append((time.perf_counter() - start) * 1000.0)
    ms = float(np.median(times))
    return int(math.ceil(ms / (1000.0 * dt) - 1e-9)), ms


def evaluate_task(
    executor,
    task_name: str,
    request: EvalRequest | None = None,
    image_size: int | None = None,
) -> dict:
    """Metrics over `request.trials` episodes of `executor` (a policy.runner.WindowExecutor)
    with the protocol's seeds and, if asked, its occlusion or duck move."""
    request = request or EvalRequest()
    info = task(task_name)
    protocol = info.protocol
    size = image_size or executor.config.image_size or 96
    driver = PolicyDriver(executor, SamplerSettings(denoising_steps=request.denoising_steps))
    # the drum's strike count (scenes.make's target_hits); none: the env's default, 3
    options = {} if request.count is None else {"target_hits": request.count}
    if request.held_out:
        options["phrasings"] = "held_out"
    perturbations = protocol.perturbations(occlude=request.occlude, move_duck=request.move_duck)
    seeds = protocol.seeds(request.seed, request.trials)
    desc = f"eval {executor.method} on {task_name}"
    delay = measured_ms = None
    if request.asynchronous:
        delay, measured_ms = request.delay_steps, None
        if delay is None:
            make = lambda: info.make_env(image_size=size, **options)  # noqa: E731
            delay, measured_ms = measure_delay_steps(executor, make, seeds[0], request)
    if request.video_dir:
        from app.video import record_episodes

        results = record_episodes(
            lambda: info.make_env(image_size=size, **options),
            driver,
            seeds,
            request.video_dir,
            instruction=request.instruction,
            perturbations=perturbations,
            ground=request.ground,
            progress=request.progress,
            desc=desc,
        )
    else:
        results = run_episodes(
            lambda: info.make_env(image_size=size, **options),
            driver,
            seeds,
            instruction=request.instruction,
            perturbations=perturbations,
            ground=request.ground,
            progress=request.progress,
            desc=desc,
            asynchronous=request.asynchronous,
            delay_steps=delay,
        )
    metrics = summarize(results)
    if request.asynchronous:
        # execution gaps are then the executed transitions (prev[h + d - 1] to new[d])
        metrics["replanning"] = "asynchronous"
        metrics["delay_steps"] = int(delay)
        metrics["delay_measured_ms"] = None if measured_ms is None else round(measured_ms, 1)
        metrics["late_windows"] = int(sum(r.late_windows for r in results))
    metrics["occluded_from_step"] = protocol.occlude_from_step if request.occlude else None
    metrics["duck_moved_at_step"] = protocol.move_duck_at_step if request.move_duck else None
    if request.count is not None:
        metrics["target_hits"] = request.count
    if request.held_out:
        metrics["phrasings"] = "held_out"
    if not request.ground:
        metrics["grounding"] = "off"
    read_as = {r.instruction: r.read_as for r in results if r.read_as is not None}
    if read_as:  # what grounding handed the policy instead of the text
        metrics["read_as"] = dict(sorted(read_as.items()))
    if request.move_duck:
        moves = [p for r in results for p in r.perturbations if p["kind"] == "move_duck"]
        metrics["duck_moves_cm"] = [
            round(100 * float(np.linalg.norm(np.subtract(m["to"], m["from"])[:2])), 2)
            for m in moves
        ]
    return metrics
