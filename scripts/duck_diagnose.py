"""Why duck policies fail: where the bowl goes down, from which side, and what the data holds.

    python scripts/duck_diagnose.py rollout --method diff_control --seeds 10000-10004
    python scripts/duck_diagnose.py rollout --method expert --seeds 10000-10004
    python scripts/duck_diagnose.py rollout --method diffusion_policy --seeds 0-9 --occlude
    python scripts/duck_diagnose.py rollout --method diff_control --seeds 10000 --trace 1 --spread 16
    python scripts/duck_diagnose.py samples --method diff_control --seeds 0-9 --n 16 --at-step 16
    python scripts/duck_diagnose.py follow --method diffusion_policy --seeds 10000-10004
    python scripts/duck_diagnose.py handover --method diff_control --seeds 10500-10529 --occlude
    python scripts/duck_diagnose.py fit --method diffusion_policy --data data/duck_v3.zarr --episodes 0-19
    python scripts/duck_diagnose.py data data/duck_v3.zarr data/duck.zarr

The scoop is read from geometry only, the same way for the expert, a policy and a dataset:

- **side** of a window (or an action): its yaw relative to the line robot -> duck. The expert
  turns the scoop 1.25-1.5 rad one way ("right", > 0) or the other ("left", < 0); a yaw within
  MIDDLE_RAD of the line is "middle", the average of the two sides (narrower turns also come
  from scenes where a wall cramps one side).
- **sink**: the bowl floor (the TCP) goes from above the surface to SUNK_M below it. At each
  sink the distance from the bowl's centre to the duck (the expert sinks 11.9-13.9 cm behind
  it; the average of the two sides 1-4 cm from it, i.e. onto the duck), the angle of the bowl
  round the duck and whether the bowl's leading axis points at the duck (yaw alignment).
- **under**: the closest the bowl's centre comes to the duck's while sunk (the expert ends its
  slide within 1.2 cm; UNDER_CM counts as under).
- **touch**: the first control step at which the ladle is in contact with the duck (MuJoCo's
  contacts, `DuckEnv.ladle_touches_duck`) and the bowl floor's height then: above the water
  the bowl came down on the duck, an approach too close, which pushes it away; with the
  bowl centre's distance from the duck then and how far the duck moves in the next 10 steps.
- **advance**: how far a window carries the bowl towards the duck over the h actions executed
  from it (while sunk; the expert slides 0.8-1.2 cm per step), and the jump at each replan.

`rollout` runs episodes through `app.episode.Episode` (the evaluation's loop, `--occlude` is
its protocol: blocked from control step 20) and prints one line per episode and a summary;
`samples` draws N windows from one observation (at the reset, or after the expert's first K
steps with Diff-Control conditioned on the expert's own window) and counts their sides;
`follow` moves the duck 8 cm at the reset and measures how much the first window follows
(same noise); `handover` lets the last-seen expert (docs/scenes.md) drive the first
`--at-step` K steps (20: the step the evaluation blocks the camera) and the policy the rest,
Diff-Control conditioned on the expert's window [K - h, K - h + W), the convention it is
trained with: can the policy finish a scoop from a demonstrator's state and plan, with the
camera blocked or not? It also prints the last-seen expert's own success on those seeds.
`fit` compares sampled windows with the recorded ones on a dataset's own
observations; `expert` runs the shipped expert (camera off) and prints its success and sunk-phase
ambiguity; `data` prints a dataset's pauses, sides, sinks, blocked frames and how
ambiguous its sunk phase is (`wet_ambiguity`). `rollout --spread N` also draws N windows at
every sunk replan (the rollout unchanged). `--json` prints one JSON
object last. Seeds: "10000-10004" or "0,3,5".
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: |yaw - bearing of the duck| below this (rad) is the "middle" side (expert: 1.25-1.5 rad).
MIDDLE_RAD = 0.5
#: bowl floor this far below the surface (m) counts as sunk (the expert sinks 6.6-7.8 cm).
SUNK_M = 0.03
#: ... and it counts as out again once above the surface by this much (hysteresis).
OUT_M = 0.0
#: bowl centre within this of the duck's while sunk (cm) counts as under it (success needs
#: the duck within the bowl radius, 6.5 cm).
UNDER_CM = 5.0
METHODS = ("expert", "image_bc", "modattn", "bcz_lstm", "diffusion_policy", "diff_control", "bid")


class DiagnoseError(Exception):
    """A bad argument or input, reported in one line."""


# ---- geometry (numpy only; tested) ----------------------------------------------------------


def wrap(angle):
    """Angle(s) wrapped into [-pi, pi)."""
    return (np.asarray(angle, dtype=float) + math.pi) % (2 * math.pi) - math.pi


def relative_yaw(yaw, duck_xy) -> np.ndarray:
    """The scoop direction relative to the line robot (origin) -> duck, rad (> 0: "right")."""
    duck_xy = np.asarray(duck_xy, dtype=float)
    return wrap(np.asarray(yaw, dtype=float) - np.arctan2(duck_xy[..., 1], duck_xy[..., 0]))


def side_of(rel_yaw: float, middle: float = MIDDLE_RAD) -> str:
    """ "right", "left" or "middle" for a relative yaw (rad)."""
    if rel_yaw > middle:
        return "right"
    if rel_yaw < -middle:
        return "left"
    return "middle"


def sink_events(floor_height: np.ndarray, sunk: float = SUNK_M, out: float = OUT_M) -> list[int]:
    """Indices at which the bowl floor goes below -`sunk` (m, relative to the surface) after
    having been above `out` (or at the start); one index per dip."""
    events, down = [], False
    for i, h in enumerate(np.asarray(floor_height, dtype=float)):
        if not down and h < -sunk:
            events.append(i)
            down = True
        elif down and h > out:
            down = False
    return events


def sink_geometry(bowl_xy, yaw: float, duck_xy) -> dict:
    """At one sink: distance bowl -> duck (cm), the bowl's angle round the duck relative to
    the line robot -> duck (deg; the expert's right side is about -100, left +100, 180 is
    between the robot and the duck), and the yaw alignment: the bowl's leading axis against
    the direction bowl -> duck (deg; 0 = it leads at the duck, as the expert's does)."""
    bowl_xy, duck_xy = np.asarray(bowl_xy, dtype=float), np.asarray(duck_xy, dtype=float)
    d = bowl_xy - duck_xy
    bearing = math.atan2(duck_xy[1], duck_xy[0])
    to_duck = math.atan2(-d[1], -d[0])
    return {
        "dist_cm": float(np.linalg.norm(d) * 100.0),
        "around_deg": float(np.degrees(wrap(math.atan2(d[1], d[0]) - bearing))),
        "align_deg": float(np.degrees(wrap(yaw - to_duck))),
    }


def side_flips(sides: list[str]) -> int:
    """How often consecutive non-middle sides differ (a policy changing its mind)."""
    clear = [s for s in sides if s != "middle"]
    return sum(a != b for a, b in zip(clear, clear[1:], strict=False))


def parse_seeds(text: str) -> list[int]:
    """ "10000-10004" -> [10000, ..., 10004]; "0,3,5" -> [0, 3, 5]."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise DiagnoseError(
            f'Seeds should look like "10000-10004" or "0,3,5"; got {text!r}.'
        ) from None
    if not seeds or min(seeds) < 0:
        raise DiagnoseError(f"Seeds should be non-negative integers; got {text!r}.")
    return seeds


def replan_motion(log: dict, surface: float) -> tuple[list[float], list[float]]:
    """While the bowl is sunk: at each replan the jump from the last executed action to the
    new window's first, and over each window its advance (first to last executed action),
    both projected on the direction bowl -> duck (cm; > 0 towards the duck). A continuous
    slide has jumps of one step's motion (about +1 cm) and advances of about +7 cm."""
    acts = np.asarray(log.get("action", []), dtype=float)
    replan = list(log.get("replan", []))
    duck = np.asarray(log["duck"])
    jumps, advances = [], []
    starts = [i for i, r in enumerate(replan) if r]
    for k, i in enumerate(starts):
        if i == 0 or acts[i, 2] - surface > -SUNK_M or acts[i - 1, 2] - surface > -SUNK_M:
            continue
        d = duck[i, :2] - acts[i - 1, :2]
        n = np.linalg.norm(d)
        if n < 1e-6:
            continue
        u = d / n
        jumps.append(float((acts[i, :2] - acts[i - 1, :2]) @ u * 100.0))
        end = (starts[k + 1] if k + 1 < len(starts) else len(acts)) - 1
        advances.append(float((acts[end, :2] - acts[i, :2]) @ u * 100.0))
    return jumps, advances


def summarize_episode(log: dict, surface: float) -> dict:
    """One episode's diagnosis from its per-step log (arrays over steps 0..T: `tcp` (T+1, 3),
    `yaw` (T+1,), `duck` (T+1, 3), `duck_height` (T+1,)) and per-replan `window_rel_yaw`."""
    tcp, duck = np.asarray(log["tcp"]), np.asarray(log["duck"])
    yaw = np.asarray(log["yaw"])
    floor = tcp[:, 2] - surface
    sinks = sink_events(floor)
    first = sink_geometry(tcp[sinks[0], :2], yaw[sinks[0]], duck[sinks[0], :2]) if sinks else None
    sunk = floor < -SUNK_M
    gaps = np.linalg.norm(tcp[:, :2] - duck[:, :2], axis=1) * 100.0
    sides = [side_of(r) for r in log.get("window_rel_yaw", [])]
    jumps, advances = replan_motion(log, surface)
    touch = first_touch(log.get("touch", []), floor)
    return {
        "replan_jump_toward_duck_cm": float(np.mean(jumps)) if jumps else None,
        "window_advance_toward_duck_cm": float(np.mean(advances)) if advances else None,
        "seed": log["seed"],
        "success": bool(log["success"]),
        "steps": int(len(tcp) - 1),
        "sinks": len(sinks),
        "first_sink_step": sinks[0] if sinks else None,
        "first_sink": first,
        "closest_sunk_cm": float(gaps[sunk].min()) if sunk.any() else None,
        "steps_sunk": int(sunk.sum()),
        "duck_lowest_cm": float(np.min(log["duck_height"]) * 100.0),
        "sides": sides,
        "side_flips": side_flips(sides),
        "middle_windows": sides.count("middle"),
        "strategy": log.get("strategy", ""),
        "first_touch_step": touch[0] if touch else None,
        "first_touch_floor_cm": touch[1] if touch else None,
        "first_touch_gap_cm": float(gaps[touch[0]]) if touch else None,
        "first_touch_push_cm": _push_cm(duck, touch[0]) if touch else None,
    }


#: steps after the first touch over which `first_touch_push_cm` measures the duck's move
PUSH_STEPS = 10


def _push_cm(duck: np.ndarray, step: int) -> float:
    """How far (cm, horizontally) the duck moves in the PUSH_STEPS steps after `step`."""
    end = min(step + PUSH_STEPS, len(duck) - 1)
    return float(np.linalg.norm(duck[end, :2] - duck[step, :2]) * 100.0)


def first_touch(touch: list[bool], floor_height: np.ndarray) -> tuple[int, float] | None:
    """The first step at which the ladle touches the duck and the bowl floor's height above
    the surface then (cm; > 0: the bowl came down onto the duck from above the water rather
    than sliding under it), or None if it never does."""
    for t, on in enumerate(touch):
        if on:
            return t, float(floor_height[t] * 100.0)
    return None


# ---- running episodes -----------------------------------------------------------------------


def _driver(
    method: str,
    checkpoint: str | None,
    denoising_steps: int | None,
    expert_options: dict | None = None,
):
    from app.episode import ExpertDriver, PolicyDriver, SamplerSettings

    if method == "expert":
        if checkpoint or denoising_steps:
            raise DiagnoseError(
                "--checkpoint and --denoising-steps apply to policies, not the expert."
            )
        if expert_options:
            from functools import partial

            import scenes
            from app.catalogue import task
            from scenes.errors import SceneError

            make = partial(scenes.expert, **expert_options)
            probe = task("duck").make_env(camera=False)
            try:  # a bad option is refused here, before any episode runs
                make(probe)
            except SceneError as exc:
                raise DiagnoseError(str(exc)) from None
            finally:
                probe.close()
            return ExpertDriver(make), None
        return ExpertDriver(), None
    if expert_options:
        raise DiagnoseError("--blocked-view, --aim-every and --look-ahead apply to the expert.")
    from app.checkpoints import load_executor
    from policy.errors import CheckpointError

    try:
        executor = load_executor("duck", method, checkpoint=checkpoint)
    except CheckpointError as exc:
        raise DiagnoseError(f"Cannot load the {method} duck checkpoint: {exc}") from None
    return PolicyDriver(executor, SamplerSettings(denoising_steps=denoising_steps)), executor


def trace_rows(log: dict, surface: float, every: int = 4) -> list[dict]:
    """Every `every`-th step: bowl floor height (cm), bowl -> duck distance (cm), the duck's
    speed (cm/s, over the last step) and the bowl's speed towards the duck (cm/s)."""
    tcp, duck = np.asarray(log["tcp"]), np.asarray(log["duck"])
    out = []
    for t in range(0, len(tcp), every):
        d = duck[t, :2] - tcp[t, :2]
        dist = float(np.linalg.norm(d))
        dv = duck[t] - duck[max(t - 1, 0)]
        bv = tcp[t] - tcp[max(t - 1, 0)]
        toward = float(bv[:2] @ d / dist) if dist > 0 else 0.0
        out.append(
            {
                "step": t,
                "floor_cm": round(float(tcp[t, 2] - surface) * 100, 1),
                "dist_cm": round(dist * 100, 1),
                "duck_speed_cms": round(float(np.linalg.norm(dv[:2])) * 1000, 1),
                "bowl_toward_duck_cms": round(toward * 1000, 1),
                "duck_height_cm": round(float(log["duck_height"][t]) * 100, 1),
            }
        )
    return out


def window_advance_cm(windows: np.ndarray, duck_xy, h: int) -> np.ndarray:
    """(N,) how far each window (N, W, A) carries the bowl towards the duck over its first h
    actions (cm): (w[h-1] - w[0]) projected on the direction w[0] -> duck."""
    windows = np.asarray(windows, dtype=float)
    d = np.asarray(duck_xy, dtype=float)[None] - windows[:, 0, :2]
    u = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return np.sum((windows[:, h - 1, :2] - windows[:, 0, :2]) * u, axis=1) * 100.0


def rollout(
    method,
    seeds,
    occlude=False,
    checkpoint=None,
    denoising_steps=None,
    trace=0,
    spread=0,
    expert_options=None,
) -> list[dict]:
    """Run one episode per seed and return each episode's `summarize_episode` (with
    `trace_rows` every `trace` steps if trace > 0). With `spread` N > 0, at every replan
    with the bowl sunk N more windows are drawn from the same observation and condition
    (the sampler's generator saved and restored, so the rollout is the one without them)
    and their advances towards the duck kept: are the windows a mix of "hold" and "slide",
    or all slow? `expert_options` (method "expert"): `scenes.expert`'s keywords
    (`blocked_view`, `aim_every`, `look_ahead`)."""
    from app.catalogue import EvalProtocol, task
    from app.episode import Episode, Occlude

    driver, executor = _driver(method, checkpoint, denoising_steps, expert_options)
    if spread and executor is None:
        raise DiagnoseError("--spread needs a policy (the expert draws no windows).")
    env = task("duck").make_env()
    schedule = [Occlude(start=EvalProtocol().occlude_from_step)] if occlude else []
    out = []
    try:
        surface = float(env.unwrapped.surface_z)
        for seed in seeds:
            log = {
                "seed": seed,
                "tcp": [],
                "yaw": [],
                "duck": [],
                "duck_height": [],
                "window_rel_yaw": [],
                "action": [],
                "replan": [],
                "spread": [],
                "touch": [],
            }

            def observe(event, log=log):
                log["touch"].append(bool(env.unwrapped.ladle_touches_duck()))
                log["tcp"].append(np.asarray(event.info["ee_pos"], dtype=float))
                log["yaw"].append(float(event.obs["ee_pose"][5]))
                log["duck"].append(np.asarray(event.info["duck_pos"], dtype=float))
                log["duck_height"].append(float(event.info["duck_height"]))
                if event.action is not None:
                    log["action"].append(np.asarray(event.action[:3], dtype=float))
                    log["replan"].append(bool(event.replanned))
                if event.replanned and event.plan.window is not None:
                    w = np.asarray(event.plan.window)
                    rel = relative_yaw(np.mean(w[:, 5]), log["duck"][-2][:2])
                    log["window_rel_yaw"].append(float(rel))
                    h = len(event.plan.actions)
                    sunk = w[0, 2] - surface < -SUNK_M
                    if spread and sunk and event.plan.observation is not None:
                        state = executor.generator.get_state()
                        extra = executor.sample(
                            event.plan.observation, spread, prev_window=event.plan.prev_window
                        )
                        executor.generator.set_state(state)
                        duck_xy = log["duck"][-2][:2]
                        log["spread"].append(
                            {
                                "step": event.plan.step,
                                "executed_cm": float(window_advance_cm(w[None], duck_xy, h)[0]),
                                "samples_cm": window_advance_cm(extra, duck_xy, h).tolist(),
                            }
                        )

            episode = Episode(env, driver, seed, perturbations=schedule, observer=observe)
            result = episode.run()
            log["success"] = result.success
            if method == "expert":
                log["strategy"] = driver.expert.strategy
            row = summarize_episode(log, surface)
            if spread:
                row["spread"] = log["spread"]
            if trace:
                row["trace"] = trace_rows(log, surface, every=trace)
            out.append(row)
    finally:
        env.close()
    return out


def samples(method, seeds, n=16, at_step=0, checkpoint=None, denoising_steps=None) -> list[dict]:
    """N windows from one observation per seed: at the reset (at_step 0) or after the
    expert's first `at_step` steps (Diff-Control conditioned on the expert's window
    [at_step - h, at_step - h + W), the convention it is trained with). Each window's side."""
    from app.catalogue import task
    from app.episode import Episode, ExpertDriver
    from app.observation import policy_obs

    if method == "expert":
        raise DiagnoseError("samples needs a policy (the expert draws no windows).")
    _, executor = _driver(method, checkpoint, denoising_steps)
    cfg = executor.config
    W, h = cfg.window, cfg.execution_horizon
    if at_step and at_step < h:
        raise DiagnoseError(f"--at-step should be 0 or at least h = {h}.")
    env = task("duck").make_env()
    rows = []
    try:
        for seed in seeds:
            expert = ExpertDriver()
            captured = {}
            actions = []

            def observe(event, actions=actions, captured=captured):
                if event.action is not None:
                    actions.append(np.asarray(event.action, dtype=np.float32))
                if event.step == at_step:
                    captured["obs"] = event.obs
                    captured["duck"] = np.asarray(event.info["duck_pos"], dtype=float)

            ep = Episode(env, expert, seed, observer=observe, render_every_step=True)
            lang = ep.lang
            if lang is None:
                from policy.language import get_text_encoder

                lang = get_text_encoder().encode([ep.instruction])[0]
            ep.run()
            if "obs" not in captured:
                raise DiagnoseError(f"Seed {seed}: the expert finished before step {at_step}.")
            prev = None
            acts = np.stack(actions)
            ahead = acts[np.clip(np.arange(at_step, at_step + W), 0, len(acts) - 1)]
            if at_step:
                idx = np.clip(np.arange(at_step - h, at_step - h + W), 0, len(acts) - 1)
                prev = acts[idx]
            executor.reset(seed=seed)
            windows = executor.sample(policy_obs(captured["obs"], lang), n, prev_window=prev)
            duck = captured["duck"][:2]
            rel = [float(relative_yaw(np.mean(w[:, 5]), duck)) for w in windows]
            sides = [side_of(r) for r in rel]
            ends = [float(np.linalg.norm(w[-1, :2] - duck) * 100.0) for w in windows]
            # How far each window is from the expert's own next window (cm, mean over steps).
            errs = [
                float(np.linalg.norm(w[:, :3] - ahead[:, :3], axis=1).mean() * 100.0)
                for w in windows
            ]
            same = [e for e, sd in zip(errs, sides, strict=False) if sd == expert.expert.strategy]
            rows.append(
                {
                    "seed": seed,
                    "expert_side": expert.expert.strategy,
                    "right": sides.count("right"),
                    "left": sides.count("left"),
                    "middle": sides.count("middle"),
                    "rel_yaw_deg": [round(math.degrees(r)) for r in rel],
                    "end_to_duck_cm": [round(e, 1) for e in ends],
                    "expert_end_to_duck_cm": round(
                        float(np.linalg.norm(ahead[-1, :2] - duck) * 100.0), 1
                    ),
                    "error_cm": [round(e, 1) for e in errs],
                    "error_same_side_cm": round(float(np.mean(same)), 1) if same else None,
                    "error_best_cm": round(min(errs), 1),
                }
            )
    finally:
        env.close()
    return rows


class _Handover:
    """An episode driver: the recorded expert actions for steps 0..K-1, then the policy
    (its executor's previous window set to the expert's window [K - h, K - h + W) at step K)."""

    name = "handover"
    reads_image = True
    reads_language = True

    def __init__(self, policy_driver, executor, at_step: int) -> None:
        self.policy, self.executor, self.at_step = policy_driver, executor, at_step
        self.actions: np.ndarray | None = None

    def reset(self, env, seed: int) -> None:
        self.policy.reset(env, seed)

    def plan(self, env_obs, info, lang, step):
        from app.episode import Plan

        if step < self.at_step:
            return Plan(actions=self.actions[step][None], step=step)
        ex = self.executor
        if step == self.at_step and getattr(ex.policy, "uses_history", False):
            W, h = ex.config.window, ex.config.execution_horizon
            idx = np.clip(np.arange(step - h, step - h + W), 0, len(self.actions) - 1)
            ex.prev_window = self.actions[idx].astype(np.float32)
        return self.policy.plan(env_obs, info, lang, step)


def handover(method, seeds, at_step=20, occlude=False, checkpoint=None, denoising_steps=None):
    """Per seed: whether the last-seen expert, blind from the evaluation's occlusion step,
    scoops; and whether the policy, taking over from that expert's episode at `at_step`,
    scoops (camera blocked from that step too if `occlude`)."""
    from functools import partial

    import scenes
    from app.catalogue import EvalProtocol, task
    from app.episode import Episode, ExpertDriver, Occlude

    driver, executor = _driver(method, checkpoint, denoising_steps)
    if executor is None:
        raise DiagnoseError("handover needs a policy to hand the episode over to.")
    h = executor.config.execution_horizon
    if at_step < h:
        raise DiagnoseError(f"--at-step should be at least h = {h}.")
    blind_from = EvalProtocol().occlude_from_step
    expert = ExpertDriver(partial(scenes.expert, blocked_view="last-seen"))
    schedule = [Occlude(start=blind_from)]
    env = task("duck").make_env()
    rows = []
    try:
        for seed in seeds:
            actions: list[np.ndarray] = []

            def observe(event, actions=actions):
                if event.action is not None:
                    actions.append(np.asarray(event.action, dtype=np.float64))

            ran = Episode(env, expert, seed, perturbations=schedule, observer=observe).run()
            if len(actions) <= at_step:
                raise DiagnoseError(f"Seed {seed}: the expert finished before step {at_step}.")
            taker = _Handover(driver, executor, at_step)
            taker.actions = np.stack(actions)
            took = Episode(env, taker, seed, perturbations=schedule if occlude else []).run()
            rows.append(
                {"seed": seed, "expert_blind": bool(ran.success), "policy": bool(took.success)}
            )
    finally:
        env.close()
    return rows


def _fmt_handover(method: str, rows: list[dict], at_step: int, occlude: bool) -> str:
    n = len(rows)
    exp = sum(r["expert_blind"] for r in rows)
    pol = sum(r["policy"] for r in rows)
    from app.catalogue import EvalProtocol

    blind_from = EvalProtocol().occlude_from_step
    view = f"blocked from step {blind_from}" if occlude else "camera clear"
    return (
        f"{method} taking over at step {at_step} ({view}): {pol}/{n} scoop; the last-seen "
        f"expert blind from step {blind_from} on the same seeds: {exp}/{n}"
    )


def fit(method, data, episodes, n=4, every=8, checkpoint=None, denoising_steps=None) -> dict:
    """How closely a policy reproduces its own training windows: for recorded steps
    0, every, 2 every, ... of the given episodes of `data`, N windows sampled from the
    recorded observation (Diff-Control conditioned on the recorded previous window, none at
    step 0) against the recorded window: mean xyz distance over the W steps (cm) and the
    mean |yaw| difference (deg), best of N and mean of N, split by whether the bowl is in
    the water and whether the frame is blocked."""
    import zarr

    from policy.language import get_text_encoder
    from scenes.duck import WATER_SURFACE

    _, executor = _driver(method, checkpoint, denoising_steps)
    W, h = executor.config.window, executor.config.execution_horizon
    try:
        g = zarr.open_group(str(data), mode="r")
        action = np.asarray(g["data/action"][:], dtype=np.float32)
        ends = np.asarray(g["meta/episode_ends"][:], dtype=np.int64)
        ee = np.asarray(g["data/ee_pose"][:], dtype=np.float32)
        duck = np.asarray(g["data/target_pos"][:], dtype=np.float32)
        instr = [str(x) for x in g["meta/instruction"][:]]
        occluded = np.asarray(g["data/occluded"][:], bool) if "occluded" in g["data"] else None
        image = g["data/image"]
    except Exception as exc:
        raise DiagnoseError(
            f"{data} is not a duck dataset ({type(exc).__name__}: {exc})."
        ) from None
    if occluded is None:
        occluded = np.zeros(len(action), bool)
    if max(episodes) >= len(ends):
        raise DiagnoseError(f"{data} has {len(ends)} episodes; asked for episode {max(episodes)}.")
    encoder = get_text_encoder()
    starts = np.r_[0, ends[:-1]]
    rows = []
    for e in episodes:
        s, end = int(starts[e]), int(ends[e])
        lang = encoder.encode([instr[e]])[0]
        acts = action[s:end]
        for t in range(0, end - s, every):
            ahead = acts[np.clip(np.arange(t, t + W), 0, len(acts) - 1)]
            prev = None if t == 0 else acts[np.clip(np.arange(t - h, t - h + W), 0, len(acts) - 1)]
            obs = {"image": np.asarray(image[s + t]), "state": ee[s + t], "lang": lang}
            executor.reset(seed=1000 * e + t)
            windows = executor.sample(obs, n, prev_window=prev)
            pos = (
                np.linalg.norm(windows[:, :, :3] - ahead[None, :, :3], axis=2).mean(axis=1) * 100.0
            )
            yaw = np.degrees(np.abs(wrap(windows[:, :, 5] - ahead[None, :, 5]))).mean(axis=1)
            # Advance towards the duck over the h executed actions, recorded and sampled (cm).
            d = duck[s + t, :2] - ahead[0, :2]
            u = d / max(float(np.linalg.norm(d)), 1e-6)
            rec_adv = float((ahead[h - 1, :2] - ahead[0, :2]) @ u * 100.0)
            pol_adv = float(np.mean((windows[:, h - 1, :2] - windows[:, 0, :2]) @ u) * 100.0)
            moved = np.linalg.norm(np.diff(ahead[:, :3], axis=0), axis=1)
            rest = np.flatnonzero(moved >= 1e-6)
            # a pause: a still step followed later in the window by motion (not the final hold)
            paused = bool(len(rest) and np.any(moved[: rest[-1]] < 1e-6))
            rows.append(
                {
                    "episode": e,
                    "step": t,
                    "pause": paused,
                    "wet": bool(acts[t, 2] < WATER_SURFACE),
                    "blocked": bool(occluded[s + t]),
                    "advance_recorded_cm": rec_adv,
                    "advance_sampled_cm": pol_adv,
                    "pos_best_cm": float(pos.min()),
                    "pos_mean_cm": float(pos.mean()),
                    "yaw_mean_deg": float(yaw.mean()),
                }
            )

    def agg(sel):
        sel = [r for r in rows if sel(r)]
        if not sel:
            return None
        return {
            "windows": len(sel),
            "pos_best_cm": round(float(np.mean([r["pos_best_cm"] for r in sel])), 2),
            "pos_mean_cm": round(float(np.mean([r["pos_mean_cm"] for r in sel])), 2),
            "yaw_mean_deg": round(float(np.mean([r["yaw_mean_deg"] for r in sel])), 1),
            "advance_recorded_cm": round(
                float(np.mean([r["advance_recorded_cm"] for r in sel])), 2
            ),
            "advance_sampled_cm": round(float(np.mean([r["advance_sampled_cm"] for r in sel])), 2),
        }

    return {
        "all": agg(lambda r: True),
        "step 0": agg(lambda r: r["step"] == 0),
        "clear, bowl above water": agg(
            lambda r: not r["blocked"] and not r["wet"] and r["step"] > 0
        ),
        "clear, bowl in water": agg(lambda r: not r["blocked"] and r["wet"]),
        "blocked": agg(lambda r: r["blocked"]),
        "clear, a pause in the window": agg(
            lambda r: not r["blocked"] and r["pause"] and r["step"] > 0
        ),
        "clear, no pause in the window": agg(
            lambda r: not r["blocked"] and not r["pause"] and r["step"] > 0
        ),
        "rows": rows,
    }


#: duck moves of the `follow` test (m): 8 cm along x and y, both ways.
FOLLOW_MOVES = ((0.08, 0.0), (-0.08, 0.0), (0.0, 0.08), (0.0, -0.08))


def follow_gain(before: np.ndarray, after: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """How much of the duck's horizontal `shift` (2,) windows follow: for each pair of
    windows (N, W, A) before/after, the shift of the window's last xy projected on the
    duck's, over |shift|^2 (1: the window moves with the duck; 0: it ignores it)."""
    d = np.asarray(after)[:, -1, :2] - np.asarray(before)[:, -1, :2]
    shift = np.asarray(shift, dtype=float)
    return d @ shift / float(shift @ shift)


def follow(method, seeds, n=8, checkpoint=None, denoising_steps=None) -> dict:
    """Does the first window follow the duck? For each seed, at the reset, N windows are
    sampled, the duck is moved 8 cm (four ways, `FOLLOW_MOVES`) and N windows are sampled
    again with the same noise (the generator re-seeded), so only the image differs. The
    expert's reference: its own first W actions after the same move (a fresh reset)."""
    from app.catalogue import task
    from app.episode import Episode, ExpertDriver, PolicyDriver
    from app.observation import policy_obs
    from policy.language import get_text_encoder

    _, executor = _driver(method, checkpoint, denoising_steps)
    W = executor.config.window
    env = task("duck").make_env()
    encoder = get_text_encoder()
    policy_gain, expert_gain = [], []

    def expert_window(seed, move):
        acts = []
        driver = ExpertDriver()
        ep = Episode(env, driver, seed)
        if move is not None:
            ep.move_duck(move)
        while not ep.done and len(acts) < W:
            acts.append(ep.step().action)
        return np.stack(acts)[None]

    try:
        for seed in seeds:
            ep = Episode(env, PolicyDriver(executor), seed, encoder=encoder)
            base = env.unwrapped.duck_pos.copy()
            executor.reset(seed=seed)
            before = executor.sample(policy_obs(ep.obs, ep.lang), n)
            ref_before = expert_window(seed, base)
            for dx, dy in FOLLOW_MOVES:
                Episode(env, ExpertDriver(), seed)  # the same reset
                placed, _ = env.unwrapped.move_duck(base + np.array([dx, dy, 0.0]))
                shift = (np.asarray(placed) - base)[:2]
                if np.linalg.norm(shift) < 0.04:
                    continue  # clamped against a wall: too small a move to read
                executor.reset(seed=seed)
                after = executor.sample(policy_obs(env.unwrapped.observe(), ep.lang), n)
                policy_gain.extend(follow_gain(before, after, shift).tolist())
                expert_gain.extend(
                    follow_gain(ref_before, expert_window(seed, placed), shift).tolist()
                )
    finally:
        env.close()
    return {
        "moves": len(expert_gain),
        "policy_gain_median": float(np.median(policy_gain)),
        "policy_gain_mean": float(np.mean(policy_gain)),
        "expert_gain_median": float(np.median(expert_gain)),
        "expert_gain_mean": float(np.mean(expert_gain)),
    }


# ---- the shipped expert (camera off) -----------------------------------------------------


def expert_check(seeds) -> dict:
    """The shipped duck expert (`scenes.experts.DuckExpert`) on `seeds`, camera off: success,
    lengths, corrected demonstrations and `wet_ambiguity` of its actions (what a dataset
    collected on these seeds would hold). Until commit 63880d9 this compared a proposed
    change, since shipped (docs/evaluation.md, "Recommendation for the next duck retrain")."""
    import scenes
    from scenes.duck import WATER_SURFACE
    from scenes.experts import DuckExpert

    env = scenes.make("duck", camera=False)
    acts, ducks, ends, lengths, wins, corrected = [], [], [], [], 0, 0
    try:
        for seed in seeds:
            expert = DuckExpert(env)
            obs, info = env.reset(seed=seed)
            steps = 0
            while True:
                action = expert(obs, info)
                acts.append(action)
                ducks.append(env.unwrapped.duck_pos.copy())
                obs, _, terminated, truncated, info = env.step(action)
                steps += 1
                if terminated or truncated:
                    break
            ends.append(len(acts))
            lengths.append(steps)
            wins += bool(info["success"])
            corrected += expert.attempts > 1
    finally:
        env.close()
    a, d, e = np.asarray(acts), np.asarray(ducks), np.asarray(ends)
    return {
        "success": wins,
        "episodes": len(lengths),
        "length_mean": float(np.mean(lengths)),
        "length_max": int(max(lengths)),
        "corrected": int(corrected),
        **wet_ambiguity(a, d, np.r_[0, e[:-1]], e, WATER_SURFACE),
    }


# ---- the dataset -------------------------------------------------------------------------


def wet_ambiguity(action, duck, starts, ends, surface, h: int = 8, radius_cm: float = 1.5) -> dict:
    """How ambiguous the sunk bowl's next h steps are in a dataset: for each frame with the
    bowl sunk, its position relative to the duck in the scoop's frame (along the bowl's
    leading axis, across it with the side folded over, depth), and its advance towards the
    duck over the next h commanded actions (cm). Frames of *other* demonstrations within
    `radius_cm` are its neighbours: the spread (std) of their advances is what a policy that
    knows where the bowl is relative to the duck to that precision cannot resolve. Returns
    the median spread, the share of sunk frames whose neighbours hold both a hold-still
    (advance < 2 cm) and a slide (advance > 5 cm), and the mean advance."""
    feats, adv, epi = [], [], []
    for e, (s, end) in enumerate(zip(starts, ends, strict=False)):
        a = action[s:end]
        for t in range(len(a)):
            if a[t, 2] - surface > -SUNK_M:
                continue
            d = duck[s + t, :2] - a[t, :2]
            n = float(np.linalg.norm(d))
            if n < 1e-6:
                continue
            u = np.array([math.cos(a[t, 5]), math.sin(a[t, 5])])
            rel = a[t, :2] - duck[s + t, :2]
            across = abs(rel[0] * -u[1] + rel[1] * u[0])
            feats.append([rel @ u, across, a[t, 2] - surface])
            nxt = a[min(t + h - 1, len(a) - 1), :2]
            adv.append(float((nxt - a[t, :2]) @ (d / n)) * 100.0)
            epi.append(e)
    if len(feats) < 2:
        return {"sunk_frames": len(feats)}
    f = np.asarray(feats) * 100.0
    adv, epi = np.asarray(adv), np.asarray(epi)
    spreads, mixed = [], 0
    for i in range(len(f)):
        near = (np.linalg.norm(f - f[i], axis=1) < radius_cm) & (epi != epi[i])
        if near.sum() < 3:
            continue
        spreads.append(float(adv[near].std()))
        mixed += bool((adv[near] < 2.0).any() and (adv[near] > 5.0).any())
    return {
        "sunk_frames": int(len(f)),
        "sunk_advance_cm_mean": float(adv.mean()),
        "sunk_neighbour_spread_cm_median": float(np.median(spreads)) if spreads else None,
        "sunk_frames_still_or_slide": float(mixed / len(spreads)) if spreads else None,
        "sunk_frames_with_neighbours": len(spreads),
    }


def dataset_stats(path: str) -> dict:
    """Pauses, sides, sinks, corrections and blocked frames of a duck replay buffer."""
    import zarr

    from scenes.duck import WATER_SURFACE

    p = Path(path)
    if not p.exists():
        raise DiagnoseError(f"No dataset at {path}.")
    try:
        g = zarr.open_group(str(p), mode="r")
        action = np.asarray(g["data/action"][:], dtype=float)
        duck = np.asarray(g["data/target_pos"][:], dtype=float)
        ends = np.asarray(g["meta/episode_ends"][:], dtype=np.int64)
    except Exception as exc:
        raise DiagnoseError(
            f"{path} is not a duck dataset ({type(exc).__name__}: {exc})."
        ) from None
    if g.attrs.get("task") != "duck":
        raise DiagnoseError(f"{path} holds the {g.attrs.get('task')!r} task, not the duck.")
    occluded = (
        np.asarray(g["data/occluded"][:], dtype=bool)
        if "occluded" in g["data"]
        else np.zeros(len(action), bool)
    )
    strategy = list(g["meta/strategy"][:]) if "strategy" in g["meta"] else []
    starts = np.r_[0, ends[:-1]]
    still = np.zeros(len(action), bool)
    first_sinks, n_sinks, sides = [], [], []
    window_with_pause = 0
    windows = 0
    for s, e in zip(starts, ends, strict=False):
        a = action[s:e]
        moved = np.linalg.norm(np.diff(a[:, :3], axis=0), axis=1)
        st = np.r_[False, moved < 1e-6]
        still[s:e] = st
        sinks = sink_events(a[:, 2] - WATER_SURFACE)
        n_sinks.append(len(sinks))
        if sinks:
            i = sinks[0]
            first_sinks.append(sink_geometry(a[i, :2], a[i, 5], duck[s + i, :2]))
        sides.append(side_of(float(relative_yaw(a[0, 5], duck[s, :2]))))
        for t in range(e - s):
            windows += 1
            window_with_pause += bool(st[t : t + 16].any())
    lengths = ends - starts
    # Still steps that are pauses (mid-episode), not the final hold after the lift.
    hold = np.zeros(len(action), bool)
    for s, e in zip(starts, ends, strict=False):
        t = e - 1
        while t > s and still[t]:
            hold[t] = True
            t -= 1
    pauses = still & ~hold
    amb = wet_ambiguity(action, duck, starts, ends, WATER_SURFACE)
    dist = np.array([f["dist_cm"] for f in first_sinks])
    align = np.array([abs(f["align_deg"]) for f in first_sinks])
    return {
        "path": str(path),
        "episodes": int(len(ends)),
        "steps": int(ends[-1]),
        "length_mean": float(lengths.mean()),
        "length_sd": float(lengths.std(ddof=1)),
        "length_max": int(lengths.max()),
        "strategy_recorded": {k: strategy.count(k) for k in sorted(set(map(str, strategy)))},
        "side_by_yaw": {k: sides.count(k) for k in ("left", "middle", "right")},
        "pause_steps": int(pauses.sum()),
        "pause_fraction": float(pauses.mean()),
        "windows_with_a_pause": float(window_with_pause / windows),
        "episodes_with_a_correction": int(sum(n > 1 for n in n_sinks)),
        "first_sink_dist_cm": [float(dist.mean()), float(dist.min()), float(dist.max())],
        "first_sink_align_deg_max": float(align.max()),
        **amb,
        "blocked_frames": int(occluded.sum()),
        "blocked_fraction": float(occluded.mean()),
    }


# ---- output -----------------------------------------------------------------------------------


def _fmt_rollout(rows: list[dict]) -> str:
    lines = [
        "seed   ok steps sinks 1st-sink(step dist_cm around align)  closest_sunk_cm duck_low_cm flips middle sides"
    ]
    for r in rows:
        f = r["first_sink"]
        sink = (
            f"{r['first_sink_step']:4d} {f['dist_cm']:5.1f} {f['around_deg']:6.0f} {f['align_deg']:5.0f}"
            if f
            else "   -     -      -     -"
        )
        closest = f"{r['closest_sunk_cm']:5.1f}" if r["closest_sunk_cm"] is not None else "    -"
        sides = (
            "".join({"left": "L", "right": "R", "middle": "m"}[s] for s in r["sides"])
            or r["strategy"]
        )
        lines.append(
            f"{r['seed']:<6d} {'Y' if r['success'] else '.':>2} {r['steps']:5d} {r['sinks']:5d}   {sink}"
            f"            {closest}      {r['duck_lowest_cm']:6.1f} {r['side_flips']:5d} {r['middle_windows']:6d} {sides}"
        )
    lines.append(_summary_line(rows))
    return "\n".join(lines)


def _mean_of(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def summary(rows: list[dict]) -> dict:
    firsts = [r["first_sink"] for r in rows if r["first_sink"]]
    closest = [r["closest_sunk_cm"] for r in rows if r["closest_sunk_cm"] is not None]
    return {
        "episodes": len(rows),
        "success": sum(r["success"] for r in rows),
        "sinks_mean": float(np.mean([r["sinks"] for r in rows])),
        "first_sink_dist_cm_mean": float(np.mean([f["dist_cm"] for f in firsts]))
        if firsts
        else None,
        "first_sink_onto_duck": sum(f["dist_cm"] < 8.0 for f in firsts),
        "first_sink_abs_align_deg_mean": float(np.mean([abs(f["align_deg"]) for f in firsts]))
        if firsts
        else None,
        "closest_sunk_cm_mean": float(np.mean(closest)) if closest else None,
        "reached_under": sum(c < UNDER_CM for c in closest),
        "replan_jump_toward_duck_cm": _mean_of(rows, "replan_jump_toward_duck_cm"),
        "window_advance_toward_duck_cm": _mean_of(rows, "window_advance_toward_duck_cm"),
        "side_flips": sum(r["side_flips"] for r in rows),
        "middle_windows": sum(r["middle_windows"] for r in rows),
        "windows": sum(len(r["sides"]) for r in rows),
        "landed_on_duck": sum(_landed(r) for r in rows),
        "landed_on_duck_success": sum(_landed(r) and r["success"] for r in rows),
        "landed_gap_cm_mean": _mean_of([r for r in rows if _landed(r)], "first_touch_gap_cm"),
        "landed_push_cm_mean": _mean_of([r for r in rows if _landed(r)], "first_touch_push_cm"),
    }


def _landed(r: dict) -> bool:
    """The ladle's first touch of the duck came with the bowl floor still above the water:
    it came down on the duck (an approach too close) instead of sliding under it."""
    return r.get("first_touch_floor_cm") is not None and r["first_touch_floor_cm"] > 0.0


def _summary_line(rows: list[dict]) -> str:
    s = summary(rows)
    dist = "-" if s["first_sink_dist_cm_mean"] is None else f"{s['first_sink_dist_cm_mean']:.1f}"
    align = (
        "-"
        if s["first_sink_abs_align_deg_mean"] is None
        else f"{s['first_sink_abs_align_deg_mean']:.0f}"
    )
    return (
        f"success {s['success']}/{s['episodes']}; sinks per episode {s['sinks_mean']:.1f}; first sink "
        f"{dist} cm from the duck on average ({s['first_sink_onto_duck']} within 8 cm), |align| {align} deg; "
        f"bowl within {UNDER_CM:.0f} cm of the duck under water in {s['reached_under']}; side flips {s['side_flips']}, "
        f"middle windows {s['middle_windows']} of {s['windows']}; sunk: replan jump towards the duck "
        f"{_f(s['replan_jump_toward_duck_cm'])} cm, advance per window {_f(s['window_advance_toward_duck_cm'])} cm; "
        f"bowl came down on the duck (first touch above the water) in {s['landed_on_duck']}, "
        f"{s['landed_on_duck_success']} of them scooped"
        + (
            f" (bowl centre {s['landed_gap_cm_mean']:.1f} cm from the duck at the touch, the duck "
            f"pushed {s['landed_push_cm_mean']:.1f} cm in the next {PUSH_STEPS} steps)"
            if s["landed_on_duck"]
            else ""
        )
    )


def spread_summary(rows: list[dict]) -> dict:
    """Over every sunk replan of `rollout(spread=N)`: the advances of the extra windows."""
    samples = [a for r in rows for sp in r.get("spread", []) for a in sp["samples_cm"]]
    executed = [sp["executed_cm"] for r in rows for sp in r.get("spread", [])]
    if not samples:
        return {"replans": 0}
    a = np.asarray(samples)
    return {
        "replans": len(executed),
        "samples": int(len(a)),
        "advance_median_cm": float(np.median(a)),
        "hold_below_2cm": float(np.mean(a < 2.0)),
        "slide_above_5cm": float(np.mean(a > 5.0)),
        "executed_median_cm": float(np.median(executed)),
    }


def _fmt_spread(rows: list[dict]) -> str:
    s = spread_summary(rows)
    if not s["replans"]:
        return "spread: no replan with the bowl sunk"
    return (
        f"spread over {s['replans']} sunk replans, {s['samples']} extra windows: advance towards "
        f"the duck median {s['advance_median_cm']:.1f} cm, {100 * s['hold_below_2cm']:.0f} % under 2 cm, "
        f"{100 * s['slide_above_5cm']:.0f} % over 5 cm (executed windows: median "
        f"{s['executed_median_cm']:.1f} cm)"
    )


def _f(v) -> str:
    return "-" if v is None else f"{v:+.1f}"


def main(argv: list[str] | None = None) -> int:
    from scenes.experts import BLOCKED_VIEWS, LOOK_AHEAD_S

    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rollout", help="episodes: sinks, sides, closest approach, per episode")
    r.add_argument("--method", required=True, choices=METHODS)
    r.add_argument("--seeds", default="10000-10004")
    r.add_argument("--occlude", action="store_true", help="the evaluation's --occlude protocol")
    r.add_argument("--checkpoint", default=None)
    r.add_argument("--denoising-steps", type=int, default=None)
    r.add_argument("--trace", type=int, default=0, metavar="K", help="also print every K-th step")
    r.add_argument(
        "--spread",
        type=int,
        default=0,
        metavar="N",
        help="at each replan with the bowl sunk, draw N more windows and print their advances",
    )
    r.add_argument(
        "--blocked-view",
        choices=BLOCKED_VIEWS,
        default=None,
        help="expert: what it acts on behind the board (docs/scenes.md; default true-state)",
    )
    r.add_argument(
        "--aim-every",
        type=int,
        default=None,
        metavar="K",
        help="expert: read the duck only every K control steps (default 1)",
    )
    r.add_argument(
        "--look-ahead",
        type=float,
        default=None,
        metavar="S",
        help=f"expert: aim S seconds ahead along the duck's velocity (default {LOOK_AHEAD_S})",
    )
    r.add_argument("--json", action="store_true")
    s = sub.add_parser("samples", help="N windows from one observation: how many per side")
    s.add_argument("--method", required=True, choices=METHODS[1:])
    s.add_argument("--seeds", default="0-9")
    s.add_argument("--n", type=int, default=16)
    s.add_argument("--at-step", type=int, default=0)
    s.add_argument("--checkpoint", default=None)
    s.add_argument("--denoising-steps", type=int, default=None)
    s.add_argument("--json", action="store_true")
    f = sub.add_parser("fit", help="sampled windows against the recorded ones on training data")
    f.add_argument("--method", required=True, choices=METHODS[1:])
    f.add_argument("--data", required=True)
    f.add_argument("--episodes", default="0-9", help="episode indices of the dataset")
    f.add_argument("--n", type=int, default=4)
    f.add_argument("--every", type=int, default=8, help="recorded steps between windows")
    f.add_argument("--checkpoint", default=None)
    f.add_argument("--denoising-steps", type=int, default=None)
    f.add_argument("--json", action="store_true")
    w = sub.add_parser("follow", help="does the first window move with the duck (same noise)?")
    w.add_argument("--method", required=True, choices=METHODS[1:])
    w.add_argument("--seeds", default="0-9")
    w.add_argument("--n", type=int, default=8)
    w.add_argument("--checkpoint", default=None)
    w.add_argument("--denoising-steps", type=int, default=None)
    w.add_argument("--json", action="store_true")
    o = sub.add_parser("handover", help="the policy finishes a scoop the expert began")
    o.add_argument("--method", required=True, choices=METHODS[1:])
    o.add_argument("--seeds", default="10500-10529")
    o.add_argument("--at-step", type=int, default=20, help="the step the policy takes over")
    o.add_argument("--occlude", action="store_true", help="the camera blocked from step 20")
    o.add_argument("--checkpoint", default=None)
    o.add_argument("--denoising-steps", type=int, default=None)
    o.add_argument("--json", action="store_true")
    v = sub.add_parser("expert", help="the shipped expert's success and sunk-phase ambiguity")
    v.add_argument("--seeds", default="0-99")
    v.add_argument("--json", action="store_true")
    d = sub.add_parser("data", help="pauses, sides, sinks, corrections, blocked frames")
    d.add_argument("paths", nargs="+")
    d.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    try:
        if getattr(args, "denoising_steps", None) is not None and args.denoising_steps < 1:
            raise DiagnoseError("--denoising-steps should be at least 1.")
        if args.command == "rollout":
            from policy.fast import set_inference_threads

            set_inference_threads()
            if args.trace < 0 or args.spread < 0:
                raise DiagnoseError("--trace and --spread should be 0 (off) or a count.")
            rows = rollout(
                args.method,
                parse_seeds(args.seeds),
                args.occlude,
                args.checkpoint,
                args.denoising_steps,
                args.trace,
                args.spread,
                {
                    k: v
                    for k, v in (
                        ("blocked_view", args.blocked_view),
                        ("aim_every", args.aim_every),
                        ("look_ahead", args.look_ahead),
                    )
                    if v is not None
                },
            )
            for row in rows:
                for tr in row.get("trace", []):
                    print(f"seed {row['seed']} " + " ".join(f"{k} {v}" for k, v in tr.items()))
            print(_fmt_rollout(rows))
            if args.spread:
                print(_fmt_spread(rows))
            result = {
                "method": args.method,
                "occlude": args.occlude,
                "episodes": rows,
                "summary": summary(rows),
            }
        elif args.command == "samples":
            if args.n < 1:
                raise DiagnoseError("--n should be at least 1.")
            from policy.fast import set_inference_threads

            set_inference_threads()
            rows = samples(
                args.method,
                parse_seeds(args.seeds),
                args.n,
                args.at_step,
                args.checkpoint,
                args.denoising_steps,
            )
            for row in rows:
                print(
                    f"seed {row['seed']:5d} expert {row['expert_side']:5s}: right {row['right']:2d} left "
                    f"{row['left']:2d} middle {row['middle']:2d}  rel yaw {row['rel_yaw_deg']}  "
                    f"end-to-duck cm {row['end_to_duck_cm']} (expert {row['expert_end_to_duck_cm']}); "
                    f"error vs the expert's window cm: same side {row['error_same_side_cm']}, best {row['error_best_cm']}"
                )
            tot = {k: sum(r[k] for r in rows) for k in ("right", "left", "middle")}
            same = [r["error_same_side_cm"] for r in rows if r["error_same_side_cm"] is not None]
            tot["error_same_side_cm_mean"] = round(float(np.mean(same)), 2) if same else None
            tot["error_best_cm_mean"] = round(float(np.mean([r["error_best_cm"] for r in rows])), 2)
            print(f"all: {tot}")
            result = {"method": args.method, "at_step": args.at_step, "rows": rows, "total": tot}
        elif args.command == "follow":
            if args.n < 1:
                raise DiagnoseError("--n should be at least 1.")
            from policy.fast import set_inference_threads

            set_inference_threads()
            result = follow(
                args.method, parse_seeds(args.seeds), args.n, args.checkpoint, args.denoising_steps
            )
            print(result)
        elif args.command == "handover":
            from policy.fast import set_inference_threads

            set_inference_threads()
            rows = handover(
                args.method,
                parse_seeds(args.seeds),
                args.at_step,
                args.occlude,
                args.checkpoint,
                args.denoising_steps,
            )
            for row in rows:
                print(f"seed {row['seed']:5d} expert blind {'Y' if row['expert_blind'] else '.'} "
                      f"policy {'Y' if row['policy'] else '.'}")  # fmt: skip
            print(_fmt_handover(args.method, rows, args.at_step, args.occlude))
            result = {
                "method": args.method,
                "at_step": args.at_step,
                "occlude": args.occlude,
                "rows": rows,
                # the policy's per-seed results, as scripts/paired.py reads an evaluation
                "seeds": [r["seed"] for r in rows],
                "successes": [r["policy"] for r in rows],
            }
        elif args.command == "expert":
            result = expert_check(parse_seeds(args.seeds))
            print(
                "expert: "
                + ", ".join(
                    f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                    for k, v in result.items()
                )
            )
        elif args.command == "fit":
            if args.n < 1 or args.every < 1:
                raise DiagnoseError("--n and --every should be at least 1.")
            if not Path(args.data).exists():
                raise DiagnoseError(f"No dataset at {args.data}.")
            from policy.fast import set_inference_threads

            set_inference_threads()
            result = fit(
                args.method,
                args.data,
                parse_seeds(args.episodes),
                args.n,
                args.every,
                args.checkpoint,
                args.denoising_steps,
            )
            for key, value in result.items():
                if key != "rows":
                    print(f"{key:>26}: {value}")
            result = {"method": args.method, "data": args.data, **result}
        else:
            rows = [dataset_stats(p) for p in args.paths]
            for row in rows:
                print(json.dumps(row, indent=1))
            result = {"datasets": rows}
    except DiagnoseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
