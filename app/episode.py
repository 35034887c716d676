"""The closed loop: one episode of a driver (a policy or the scripted expert) in a task env.

This is the only place in `app/` that steps a task environment in a loop. Evaluation,
reproduction, the scripts, the figures and the demo all advance an `Episode`:

    episode = Episode(env, PolicyDriver(executor), seed=10_000)
    while not episode.done:
        event = episode.step()          # one control step
    result = episode.result()           # or simply: result = episode.run()

An episode owns, in this order at every control step: replanning when the current window is
used up (the driver sees the latest observation; a policy driver conditions on its own
previous window), rendering only the frames a replan reads, one `env.step`, the perturbation
schedule (`Occlude`, `MoveDuck`, given as data), the execution gap and the observer hook.

Execution gap (the paper's Table II smoothness measure): at each replan, the distance between
the last *executed* action of the previous window, prev[h - 1], and the first action of the
new one, new[0], over x, y, z, in cm. The first replan of an episode has none.

Asynchronous replanning (`Episode(..., asynchronous=True)`, the demo; `diffcontrol eval
--async`): the world never waits for the policy. The first window is sampled before the arm
moves; after that a window is *requested* every h steps (the steps a synchronous episode
replans at, from the same observation, conditioned on the window being executed) and sampled
on the executor's worker thread while the world goes on executing the current window. When it
*arrives* d steps after its request, its first d actions are dropped: those steps have already
run, from the previous window's actions h .. h + d - 1 (the frozen prefix, real-time chunking's
idea), and the arm goes on with new[d], new[d + 1], ... Each window's index 0 is its
observation's step, so Diff-Control's condition is exactly the training relation (the window
sampled h steps earlier). A window that arrives after the current one has run out (d > W - h)
is late: the arm holds the current window's last action meanwhile. d is either the real
arrival (the demo: the first step at which the sample is finished) or a fixed `delay_steps`
(evaluation: reproducible). With delay 0 it is the synchronous episode, action for action.
In this mode the execution gap is the executed transition: the last action run before the
switch against the first one run from the new window (new[d]).

Data collection (`scenes/dataset.py`) records expert episodes with its own short loop because
`scenes/` may not import `app/`; it is the one documented exception (docs/architecture.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from app.catalogue import task
from app.observation import policy_obs

# ---- the perturbation schedule ---------------------------------------------------------------


@dataclass(frozen=True)
class Occlude:
    """Block the camera from control step `start` until control step `stop`.

    Steps count executed actions, and the frame of step s (the observation after s actions)
    is blocked if start <= s < stop: `start=0` blocks it from the reset, `start=20` from the
    frame after the 20th action (2 s in at 10 Hz). `stop=None` keeps it blocked to the end.
    """

    start: int
    stop: int | None = None

    def __post_init__(self) -> None:
        if self.start < 0 or (self.stop is not None and self.stop <= self.start):
            raise ValueError(f"Occlude needs 0 <= start < stop. Got {self.start}, {self.stop}.")

    def blocked(self, step: int) -> bool:
        return self.start <= step and (self.stop is None or step < self.stop)


@dataclass(frozen=True)
class MoveDuck:
    """Move the duck after control step `at` (0: right after the reset).

    `to` (x, y, z in m, world frame) puts it at that point (clamped inside the tank). Without
    `to`, it moves by a random horizontal offset of `offset_cm` (low, high) cm to a free spot in
    the tank, drawn from the episode's seed (the same seed gives the same move).
    """

    at: int
    to: tuple[float, float, float] | None = None
    offset_cm: tuple[float, float] = (8.0, 12.0)

    def __post_init__(self) -> None:
        low, high = self.offset_cm
        if self.at < 0 or not 0 < low <= high:
            raise ValueError(
                f"MoveDuck needs at >= 0 and 0 < low <= high cm. Got {self.at}, {self.offset_cm}."
            )


Perturbation = Occlude | MoveDuck

# A free spot: at least this far from every tank wall (a duck closer than about 9 cm to a wall
# cannot be scooped, docs/scenes.md) and this far, horizontally, from the ladle's centre.
FREE_FROM_WALL = 0.09
FREE_FROM_LADLE = 0.11
#: Seed stream of the random duck moves, apart from everything else drawn from an episode seed.
MOVE_SEED_STREAM = 7


def random_duck_spot(
    duck_xy: np.ndarray,
    ladle_xy: np.ndarray,
    tank_xy: np.ndarray,
    offset_cm: tuple[float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """(2,) a point `offset_cm` away from `duck_xy` that is a free spot of the tank.

    tank_xy: (2, 2) inner x/y bounds (low, high). Tries random directions and distances;
    if none is free (the duck in a corner), the free candidate nearest the tank's centre is
    taken, else the nearest to it of all."""
    low = tank_xy[0] + FREE_FROM_WALL
    high = tank_xy[1] - FREE_FROM_WALL
    candidates = []
    for _ in range(200):
        angle = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(*offset_cm) / 100.0
        xy = duck_xy + dist * np.array([math.cos(angle), math.sin(angle)])
        free = bool(np.all(xy >= low) and np.all(xy <= high))
        free = free and float(np.linalg.norm(xy - ladle_xy)) >= FREE_FROM_LADLE
        if free:
            return xy
        candidates.append(xy)
    centre = tank_xy.mean(axis=0)
    return min(candidates, key=lambda xy: float(np.linalg.norm(xy - centre)))


# ---- drivers ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class SamplerSettings:
    """How a policy driver samples at each replan.

    Attributes:
        denoising_steps: inference steps of the diffusion methods; None: the checkpoint's own.
        num_samples: windows sampled per replan; the first is executed, all are shown.
    """

    denoising_steps: int | None = None
    num_samples: int = 1

    def __post_init__(self) -> None:
        if self.denoising_steps is not None and self.denoising_steps < 1:
            raise ValueError(f"denoising_steps should be at least 1. Got {self.denoising_steps}.")
        if self.num_samples < 1:
            raise ValueError(f"num_samples should be at least 1. Got {self.num_samples}.")


@dataclass(frozen=True)
class Plan:
    """What a driver decided at one replan.

    Attributes:
        actions: (k, A) the actions to execute before the next replan (h for a policy, one
            for the expert).
        window: (W, A) the window they are the head of (None for the expert).
        samples: (N, W, A) every window sampled at this replan; samples[0] is `window`.
        prev_window: (W, A) the window that conditioned this one (None at the first replan
            or for the expert).
        observation: the policy's observation dict this plan was made from.
        latency_ms: wall time of the planning call.
        step: the control step at which it was made (actions executed before it); the step
            of its observation, which its window's action 0 belongs to.
        delay_steps: asynchronous replanning: control steps from the request to the step the
            window took over (its first `delay_steps` actions were dropped: those steps ran
            from the previous window). 0 when synchronous.
        late_steps: asynchronous replanning: steps the arm held the previous window's last
            action because this window arrived after that one ran out (0: on time).
    """

    actions: np.ndarray
    window: np.ndarray | None = None
    samples: np.ndarray | None = None
    prev_window: np.ndarray | None = None
    observation: dict[str, np.ndarray] | None = None
    latency_ms: float = float("nan")
    step: int = 0
    delay_steps: int = 0
    late_steps: int = 0

    @property
    def late(self) -> bool:
        """The window arrived after the previous one had run out (asynchronous replanning)."""
        return self.late_steps > 0


class Driver(Protocol):
    """What chooses the actions: `PolicyDriver` or `ExpertDriver`."""

    #: method name ("diff_control", ..., "expert")
    name: str
    #: True if a replan reads the camera image (frames in between are not rendered).
    reads_image: bool
    #: True if a replan reads the instruction's embedding.
    reads_language: bool

    def reset(self, env, seed: int) -> None: ...

    def plan(self, env_obs: dict, info: dict, lang: np.ndarray | None, step: int) -> Plan: ...


class PolicyDriver:
    """A trained policy through a `policy.runner.WindowExecutor`: a window every h steps.

    The executor keeps the window it generated as the next call's condition (what makes
    Diff-Control stateful); sampler settings are passed to it per call, never stored on it."""

    def __init__(self, executor, sampler: SamplerSettings = SamplerSettings()) -> None:
        self.executor = executor
        self.sampler = sampler
        self.name = executor.method
        self.reads_image = executor.config.image_size is not None
        self.reads_language = executor.config.lang_dim is not None
        self._in_flight = None  # the request sampling on the executor's worker, if any

    def reset(self, env, seed: int) -> None:
        self.settle()
        self.executor.reset(seed=seed)

    def settle(self) -> None:
        """Wait for a request still sampling (an episode that ended or was abandoned while
        one was in flight), so that nothing else draws from the executor's generator."""
        pending, self._in_flight = self._in_flight, None
        if pending is not None:
            try:
                pending.future.result()
            except Exception:  # noqa: BLE001 - its episode is over; the error is not ours
                pass

    def plan(self, env_obs: dict, info: dict, lang: np.ndarray | None, step: int) -> Plan:
        ex = self.executor
        obs = policy_obs(env_obs, lang)
        prev = ex.prev_window
        actions = ex.act(
            obs,
            num_samples=self.sampler.num_samples,
            denoising_steps=self.sampler.denoising_steps,
        )
        return Plan(
            actions=actions,
            window=ex.last_window,
            samples=ex.last_samples,
            prev_window=prev,
            observation=obs,
            latency_ms=float(ex.last_latency_ms),
            step=step,
        )

    def request(self, env_obs: dict, info: dict, lang: np.ndarray | None, step: int) -> PendingPlan:
        """Start sampling the next window on the executor's worker (asynchronous replanning):
        from this observation, conditioned on the executor's previous window (the one being
        executed). Nothing changes until `receive`."""
        self.settle()
        ex = self.executor
        if ex.replan_every != ex.execution_horizon:
            raise ValueError(
                "Asynchronous replanning executes h actions per window; this executor replans "
                f"every {ex.replan_every} of h = {ex.execution_horizon}."
            )
        obs = policy_obs(env_obs, lang)
        future = ex.submit(
            obs,
            num_samples=self.sampler.num_samples,
            denoising_steps=self.sampler.denoising_steps,
        )
        self._in_flight = PendingPlan(
            future=future, step=step, observation=obs, prev_window=ex.prev_window
        )
        return self._in_flight

    def receive(self, pending: PendingPlan, delay_steps: int, late_steps: int) -> Plan:
        """The requested window, committed as the executor's next condition (waits for it if
        it is not finished: a simulated delay)."""
        samples = pending.future.result()
        if self._in_flight is pending:
            self._in_flight = None
        ex = self.executor
        window = ex.commit(samples, pending.future.latency_ms())
        h = ex.execution_horizon
        return Plan(
            actions=window[delay_steps : delay_steps + h],
            window=window,
            samples=ex.last_samples,
            prev_window=pending.prev_window,
            observation=pending.observation,
            latency_ms=float(ex.last_latency_ms),
            step=pending.step,
            delay_steps=int(delay_steps),
            late_steps=int(late_steps),
        )


@dataclass
class PendingPlan:
    """A window requested at `step` and sampling on the executor's worker thread."""

    future: Any
    step: int
    observation: dict[str, np.ndarray]
    prev_window: np.ndarray | None

    def done(self) -> bool:
        return bool(self.future.done())


class ExpertDriver:
    """The task's scripted expert (`scenes.expert`), one action per step; it reads the
    simulator's state, not the camera."""

    name = "expert"
    reads_image = False
    reads_language = False

    def __init__(self, make_expert: Callable | None = None) -> None:
        self._make_expert = make_expert
        self._expert = None
        self._env = None

    @property
    def expert(self):
        """The expert of the current env (its `phase` says what it is doing)."""
        return self._expert

    def reset(self, env, seed: int) -> None:
        if self._expert is None or self._env is not env:
            if self._make_expert is None:
                import scenes

                self._make_expert = scenes.expert
            self._expert, self._env = self._make_expert(env), env

    def plan(self, env_obs: dict, info: dict, lang: np.ndarray | None, step: int) -> Plan:
        action = np.asarray(self._expert(env_obs, info), dtype=np.float64)
        return Plan(actions=action[None], step=step)


class ReplayDriver:
    """Recorded actions played open loop, one per step; past the end the last one is held."""

    name = "replay"
    reads_image = False
    reads_language = False

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions, dtype=np.float64)
        if self.actions.ndim != 2 or len(self.actions) == 0:
            raise ValueError(f"ReplayDriver needs (T, A) actions. Got {self.actions.shape}.")

    def reset(self, env, seed: int) -> None:
        pass

    def plan(self, env_obs: dict, info: dict, lang: np.ndarray | None, step: int) -> Plan:
        return Plan(actions=self.actions[min(step, len(self.actions) - 1)][None], step=step)


# ---- the episode -----------------------------------------------------------------------------


@dataclass(frozen=True)
class StepEvent:
    """What an observer sees after the reset (step 0, no action) and after every control step.

    Attributes:
        step: control steps executed so far.
        obs: the env's observation (its image is the last rendered frame unless the episode
            renders every step).
        info: the env's info after this step.
        action: (A,) the action just executed (None at the reset).
        plan: the plan the action came from (None at the reset).
        replanned: True if `plan` was made for this step.
        execution_gap_cm: the replan's execution gap (None if no replan or the first).
        occluded: whether the camera is blocked now.
        done: the episode has ended.
    """

    step: int
    obs: dict[str, np.ndarray]
    info: dict[str, Any]
    action: np.ndarray | None
    plan: Plan | None
    replanned: bool
    execution_gap_cm: float | None
    occluded: bool
    done: bool


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    duration_s: float
    failure: str
    steps: int
    instruction: str
    execution_gaps_cm: list[float] = field(default_factory=list)
    #: the training instruction the policy was given instead of `instruction` (grounding);
    #: None when it was given `instruction` itself
    read_as: str | None = None
    progress: dict = field(default_factory=dict)
    #: what the schedule (or a caller) did: {"kind", "step", ...} per perturbation applied
    perturbations: list[dict] = field(default_factory=list)
    #: asynchronous replanning: windows that arrived after the previous one had run out
    late_windows: int = 0


def execution_gap_cm(prev_window: np.ndarray, new_window: np.ndarray, h: int) -> float:
    """The paper's execution gap in cm: |new[0] - prev[h - 1]| over x, y, z (metres in).

    prev[h - 1] is the last action executed from the previous window; new[0] is the first
    action of the next one."""
    return float(np.linalg.norm(new_window[0, :3] - prev_window[h - 1, :3]) * 100.0)


class Episode:
    """One episode, advanced a control step at a time.

    Args:
        env: a task env from `scenes.make` (duck or drum).
        driver: a `PolicyDriver` or `ExpertDriver`.
        seed: the env's reset seed and the driver's sampling seed.
        instruction: the text the policy is given (default: the episode's own); the env's
            reset reads it too (the drum takes its strike count from it).
        encoder: the sentence encoder (default: `policy.language.get_text_encoder()`, loaded
            only if the driver reads language).
        ground: give the policy the training instruction the instruction is read as
            (`app.instructions.grounding`, `self.reading`) rather than the instruction's own
            embedding; a training instruction is read as itself. False: the text's own
            embedding (the ablation, `diffcontrol eval --no-grounding`; the demo, whose gate
            has grounded it already).
        perturbations: the schedule, `Occlude` and `MoveDuck` items.
        observer: `observer(StepEvent)`, called after the reset and after every step.
        render_every_step: render every frame (videos); by default only the frames a replan
            reads are rendered.
        asynchronous: replan without waiting (see the module's docstring): the next window is
            sampled on the executor's worker while the current one executes. Applies to
            policy drivers (the expert and replays have no latency and stay synchronous).
        delay_steps: with `asynchronous`, every requested window arrives exactly this many
            control steps after its request (a simulated inference delay, reproducible;
            evaluation); None: when its sample is finished (the demo's real time).
    """

    def __init__(
        self,
        env,
        driver: Driver,
        seed: int,
        *,
        instruction: str | None = None,
        encoder=None,
        ground: bool = True,
        perturbations: Sequence[Perturbation] = (),
        observer: Callable[[StepEvent], None] | None = None,
        render_every_step: bool = False,
        asynchronous: bool = False,
        delay_steps: int | None = None,
    ) -> None:
        if delay_steps is not None and int(delay_steps) < 0:
            raise ValueError(f"delay_steps should be 0 or more. Got {delay_steps}.")
        self.env = env
        self.driver = driver
        self.seed = int(seed)
        self.perturbations = tuple(perturbations)
        for p in self.perturbations:
            if isinstance(p, MoveDuck) and not task(env.unwrapped.task).movable_duck:
                raise ValueError(f"MoveDuck applies to the duck task, not {env.unwrapped.task}.")
        self.observer = observer
        self.render_every_step = bool(render_every_step)
        self._occlusions = [p for p in self.perturbations if isinstance(p, Occlude)]
        self._scheduled_occlusion = bool(self._occlusions)
        # A given instruction is the episode's (on the drum it also sets the strike count).
        options = None if instruction is None else {"instruction": instruction}
        self.obs, self.info = env.reset(seed=self.seed, options=options)
        self.unwrapped.set_occluded(False)
        self.instruction = instruction or self.unwrapped.instruction
        self.lang = None
        #: what the instruction was read as (`policy.language.Reading`; None unless grounded)
        self.reading = None
        if driver.reads_language:
            if encoder is None:
                from policy.language import get_text_encoder

                encoder = get_text_encoder()
            given = self.instruction
            if ground:
                from app.instructions import grounding

                self.reading = grounding(self.unwrapped.task, encoder).read(self.instruction)
                given = self.reading.instruction
            self.lang = encoder.encode([given])[0]
        driver.reset(env, self.seed)
        self.steps = 0
        self.done = False
        self.plan: Plan | None = None
        self._pending: list[np.ndarray] = []
        self.asynchronous = bool(asynchronous) and hasattr(driver, "request")
        self.delay_steps = None if delay_steps is None else int(delay_steps)
        self._request: PendingPlan | None = None  # the window sampling now (asynchronous)
        self._next_request = 0  # the step the next window is requested at (asynchronous)
        self._held = 0  # steps the current window's last action was held (a late window)
        self._last_action: np.ndarray | None = None
        self._fresh_frame = True  # self.obs's image shows the world now
        self.late_windows = 0
        self._gaps: list[float] = []
        self._applied: list[dict] = []
        self._apply_schedule(fresh_frame=True)
        self._notify(None, False, None)

    # ---- reading -----------------------------------------------------------------------------
    @property
    def unwrapped(self):
        return self.env.unwrapped

    @property
    def occluded(self) -> bool:
        return bool(self.unwrapped.occluded)

    @property
    def execution_gaps_cm(self) -> list[float]:
        return list(self._gaps)

    # ---- advancing ---------------------------------------------------------------------------
    @property
    def waiting(self) -> bool:
        """A requested window is still sampling (asynchronous replanning)."""
        return self._request is not None

    def step(self) -> StepEvent:
        """Execute one control step (replanning first if the window is used up)."""
        if self.done:
            raise RuntimeError("The episode has ended; make a new one.")
        if self.asynchronous:
            return self._step_async()
        replanned, gap = False, None
        if not self._pending:
            prev = self.plan
            self.plan = self.driver.plan(self.obs, self.info, self.lang, self.steps)
            self._pending = list(self.plan.actions)
            replanned = True
            if prev is not None and prev.window is not None and self.plan.window is not None:
                gap = execution_gap_cm(prev.window, self.plan.window, len(prev.actions))
                self._gaps.append(gap)
        action = self._pending.pop(0)
        # The frame after a window's last action is the one the next replan reads.
        render = self.render_every_step or (not self._pending and self.driver.reads_image)
        return self._advance(action, render, replanned, gap)

    def _advance(self, action, render: bool, replanned: bool, gap: float | None) -> StepEvent:
        """Step the env with `action` (rendering its frame if `render`), apply the schedule."""
        self.unwrapped.render_every_step = render
        self.obs, _, terminated, truncated, self.info = self.env.step(action)
        self._fresh_frame = bool(render)
        self._last_action = np.asarray(action)
        self.steps += 1
        self.done = bool(terminated or truncated)
        self._apply_schedule(fresh_frame=render)
        if self.done:
            self.unwrapped.render_every_step = True
        return self._notify(action, replanned, gap)

    def _step_async(self) -> StepEvent:
        """One control step of asynchronous replanning (the module's docstring)."""
        driver = self.driver
        h = driver.executor.execution_horizon
        replanned, gap = False, None
        if self.plan is None:  # the first window, before the arm moves
            self.plan = driver.plan(self.obs, self.info, self.lang, self.steps)
            self._next_request = self.steps + h
            replanned = True
        else:
            replanned, gap = self._take_arrival()
        if self._request is None and self.steps >= self._next_request:
            if driver.reads_image and not self._fresh_frame:
                self.obs = self.unwrapped.observe()
                self._fresh_frame = True
            self._request = driver.request(self.obs, self.info, self.lang, self.steps)
            self._next_request = self.steps + h
            if self.delay_steps == 0:  # due at once: the synchronous episode
                replanned, gap = self._take_arrival()
        window = self.plan.window
        index = self.steps - self.plan.step
        if index < len(window):
            action = window[index]
        else:  # the next window is late: hold where this one ends
            action = window[-1]
            self._held += 1
        # Render the frame the next request reads (it is due after this step).
        render = self.render_every_step or (
            driver.reads_image and self.steps + 1 >= self._next_request and self._request is None
        )
        return self._advance(action, render, replanned, gap)

    def _take_arrival(self) -> tuple[bool, float | None]:
        """If the requested window has arrived, switch to it: (replanned, execution gap)."""
        pending = self._request
        if pending is None or not self._arrived(pending):
            return False, None
        self._request = None
        delay = self.steps - pending.step
        self.plan = self.driver.receive(pending, delay, self._held)
        if self._held:
            self.late_windows += 1
        self._held = 0
        gap = None
        if self._last_action is not None:
            # the executed transition: the last action run against the first one run from
            # the new window (new[delay]; new[0] and prev[h - 1] when synchronous)
            new = self.plan.window[min(delay, len(self.plan.window) - 1), :3]
            gap = float(np.linalg.norm(new - self._last_action[:3]) * 100.0)
            self._gaps.append(gap)
        return True, gap

    def _arrived(self, pending: PendingPlan) -> bool:
        if self.delay_steps is None:
            return pending.done()
        return self.steps - pending.step >= self.delay_steps

    def run(self) -> EpisodeResult:
        """Step to the end and return the result."""
        while not self.done:
            self.step()
        return self.result()

    def result(self) -> EpisodeResult:
        info = self.info
        progress = {}
        if "hits" in info:
            progress["hits"] = int(info["hits"])
        if "duck_height" in info:
            progress["duck_height"] = round(float(info["duck_height"]), 4)
        return EpisodeResult(
            seed=self.seed,
            success=bool(info["success"]),
            duration_s=float(info["sim_time"]),
            failure=str(info.get("failure", "")),
            steps=self.steps,
            instruction=self.instruction,
            execution_gaps_cm=list(self._gaps),
            read_as=self.reading.instruction if self.reading and self.reading.changed else None,
            progress=progress,
            perturbations=list(self._applied),
            late_windows=self.late_windows,
        )

    # ---- perturbing (the schedule, or a caller such as the demo) -----------------------------
    def set_occluded(self, occluded: bool) -> None:
        """Block (True) or clear the camera now (the observation is rendered again); a
        scheduled `Occlude` no longer applies after this."""
        self._scheduled_occlusion = False
        self._occlude(bool(occluded))
        self.obs = self.unwrapped.observe()
        self._fresh_frame = True

    def move_duck(self, xyz) -> tuple[np.ndarray, bool]:
        """Put the duck at xyz (m) now (the observation is rendered again); returns (placed
        xyz, whether it had to be clamped inside the tank)."""
        placed, clamped = self._move_duck(xyz)
        self.obs = self.unwrapped.observe()
        self._fresh_frame = True
        return placed, clamped

    def _move_duck(self, xyz) -> tuple[np.ndarray, bool]:
        if not task(self.unwrapped.task).movable_duck:
            raise ValueError(f"The {self.unwrapped.task} task has no duck to move.")
        before = self.unwrapped.duck_pos
        placed, clamped = self.unwrapped.move_duck(np.asarray(xyz, dtype=np.float64))
        self._applied.append(
            {
                "kind": "move_duck",
                "step": self.steps,
                "from": [round(float(v), 4) for v in before],
                "to": [round(float(v), 4) for v in placed],
                "clamped": bool(clamped),
            }
        )
        return placed, clamped

    def _occlude(self, occluded: bool) -> None:
        if occluded != self.occluded:
            self.unwrapped.set_occluded(occluded)
            self._applied.append(
                {"kind": "occlude" if occluded else "unocclude", "step": self.steps}
            )

    def _apply_schedule(self, fresh_frame: bool) -> None:
        """The schedule's state for the current step. If this step's frame was rendered (a
        replan, or a video, reads it) and the schedule changed the scene, it is rendered
        again, so that what is read shows the perturbation."""
        step = self.steps
        changed = False
        if self._scheduled_occlusion:
            blocked = any(p.blocked(step) for p in self._occlusions)
            changed = blocked != self.occluded
            self._occlude(blocked)
        for p in self.perturbations:
            if isinstance(p, MoveDuck) and p.at == step:
                self._move_duck(self._duck_target(p))
                changed = True
        if changed and fresh_frame:
            self.obs = self.unwrapped.observe()

    def _duck_target(self, move: MoveDuck) -> np.ndarray:
        duck = self.unwrapped.duck_pos
        if move.to is not None:
            return np.asarray(move.to, dtype=np.float64)
        rng = np.random.default_rng([MOVE_SEED_STREAM, self.seed, move.at])
        tank_xy = np.asarray(self.unwrapped.tank_bounds)[:, :2]
        ladle_xy = np.asarray(self.unwrapped.ee_pose()[:2])
        xy = random_duck_spot(duck[:2], ladle_xy, tank_xy, move.offset_cm, rng)
        return np.array([xy[0], xy[1], duck[2]])

    def _notify(self, action, replanned: bool, gap: float | None) -> StepEvent:
        event = StepEvent(
            step=self.steps,
            obs=self.obs,
            info=self.info,
            action=action,
            plan=self.plan,
            replanned=replanned,
            execution_gap_cm=gap,
            occluded=self.occluded,
            done=self.done,
        )
        if self.observer is not None:
            self.observer(event)
        return event


def run_episodes(
    make_env: Callable[[], Any],
    driver: Driver,
    seeds: Sequence[int],
    *,
    instruction: str | None = None,
    perturbations: Sequence[Perturbation] = (),
    encoder=None,
    ground: bool = True,
    progress: bool = False,
    desc: str = "episodes",
    asynchronous: bool = False,
    delay_steps: int | None = None,
) -> list[EpisodeResult]:
    """One `EpisodeResult` per seed, in one env made by `make_env()` (closed at the end);
    `ground`, `asynchronous` and `delay_steps` as `Episode`'s."""
    from tqdm.auto import tqdm

    env = make_env()
    try:
        return [
            Episode(
                env,
                driver,
                seed,
                instruction=instruction,
                encoder=encoder,
                ground=ground,
                perturbations=perturbations,
                asynchronous=asynchronous,
                delay_steps=delay_steps,
            ).run()
            for seed in tqdm(seeds, desc=desc, disable=not progress)
        ]
    finally:
        settle = getattr(driver, "settle", None)
        if settle is not None:
            settle()  # a window requested at a last step is still sampling
        env.close()
