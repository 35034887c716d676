"""The one simulation a demo server shares between all its browser tabs.

A background thread owns the environment (MuJoCo data and its offscreen GL context belong to
the thread that made them) and steps physics and policy at the control rate in real time.
Everything else talks to it through `submit`, which queues a command for that thread and
returns a future; the state the panel reads is guarded by `lock`. Drawing is delegated to a
`view` (the viser scene and panel) called from the same thread, at a rate that adapts so the
simulation never falls behind real time to feed a slow browser.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from app.web.policies import METHOD_LABELS, PolicyBook, compare_partner
from app.web.streaming import StreamRate

TASK_LABELS: dict[str, str] = {"duck": "Duck scoop", "drum": "Drum beats", "cosine": "Cosine toy"}
LABEL_TASKS = {label: task for task, label in TASK_LABELS.items()}
#: Ticks of the thread while no run is going: commands and drags still show promptly.
IDLE_DT = 0.05


@dataclass
class Plan:
    """What a policy planned at one replanning step, for the overlays.

    Attributes:
        method: the running policy.
        samples: (N, W, A) its sampled windows; samples[0] is the one executed.
        compare_method: the other policy, if `Compare` is on and it is available.
        compare_samples: (N, W, A) that policy's windows from the same observation.
        prev_window: (W, A) the window generated h steps earlier, Diff-Control's condition.
        step: control step of the episode at which it was made.
    """

    method: str
    samples: np.ndarray
    compare_method: str | None = None
    compare_samples: np.ndarray | None = None
    prev_window: np.ndarray | None = None
    step: int = 0


@dataclass
class Readouts:
    """What the panel shows, copied out under the lock."""

    task: str
    status: str
    message: str
    method: str
    hits: int | None = None
    duck_height: float | None = None
    elapsed: float = 0.0
    execution_gap_cm: float | None = None
    latency_ms: float | None = None
    realtime_factor: float | None = None
    stream_hz: float = 0.0
    steps: int = 0
    occluded: bool = False


class View(Protocol):
    """What the session calls on its drawing side (from the simulation thread)."""

    def task_changed(self, session: Session) -> None: ...

    def frame(self, session: Session) -> None: ...

    def plan(self, session: Session, plan: Plan) -> None: ...


def default_policy_obs(env_obs: dict[str, np.ndarray], lang: np.ndarray) -> dict[str, np.ndarray]:
    """The policy's observation from the environment's: used until `app.observation` exists."""
    try:
        from app.observation import policy_obs
    except ImportError:
        return {"state": env_obs["ee_pose"], "image": env_obs["image"], "lang": lang}
    return policy_obs(env_obs, lang)


def default_make_env(task: str):
    import scenes

    return scenes.make(task)


def default_expert(env) -> Callable:
    import scenes

    return scenes.expert(env)


@dataclass
class _Run:
    method: str
    instruction: str
    embedding: np.ndarray | None
    executor: Any = None
    expert: Callable | None = None
    pending: list[np.ndarray] = field(default_factory=list)


class Session:
    """The shared simulation.

    Args:
        task: "duck", "drum" or "cosine".
        policies: which policies exist and their executors.
        view: the drawing side; None draws nothing (used by tests of the session alone).
        stream_hz: most frames per second sent to browsers; 0 pauses streaming.
        make_env: `make_env(task) -> gymnasium.Env`, `scenes.make` by default.
        expert: `expert(env) -> callable(obs, info) -> action`, `scenes.expert` by default.
        policy_obs: maps (env obs, language embedding) to the policy's observation.
    """

    def __init__(
        self,
        task: str,
        policies: PolicyBook | None = None,
        view: View | None = None,
        stream_hz: float = 10.0,
        make_env: Callable = default_make_env,
        expert: Callable = default_expert,
        policy_obs: Callable = default_policy_obs,
    ) -> None:
        if task not in TASK_LABELS:
            raise ValueError(f"Unknown task {task!r}; expected one of {', '.join(TASK_LABELS)}.")
        self.lock = threading.RLock()
        self.policies = policies or PolicyBook()
        self.view = view
        self.rate = StreamRate(stream_hz)
        self._make_env = make_env
        self._make_expert = expert
        self._policy_obs = policy_obs
        self._commands: queue.Queue[tuple[Callable, tuple, Future]] = queue.Queue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._duck_target: np.ndarray | None = None
        self._dirty = True
        # One worker draws the overlays' extra samples, off the control loop.
        self._overlay_pool = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="diffcontrol-overlay"
        )
        self._overlay_busy = False
        self._overlay_request: tuple | None = None
        self._overlay_lock = threading.Lock()
        self._overlay_executors: dict[tuple, Any] = {}

        self.task = task
        self.env = None
        self.obs: dict[str, np.ndarray] | None = None
        self.info: dict[str, Any] = {}
        self.status = "idle"
        self.message = ""
        self.method = "expert" if task != "cosine" else "diff_control"
        self.num_samples = 8
        self.denoising_steps: int | None = None
        self.compare = False
        self.steps = 0
        self.run: _Run | None = None
        self.last_plan: Plan | None = None  # the newest replan
        self.drawn_plan: Plan | None = None  # the replan whose samples are drawn
        self.path: list[np.ndarray] = []
        self.execution_gap_cm: float | None = None
        self.latency_ms: float | None = None
        self.realtime_factor: float | None = None
        self._tick_times: list[float] = []

    # ---- lifecycle ----------------------------------------------------------------------
    def start(self, timeout: float = 120.0) -> None:
        """Start the simulation thread and make the first task's world."""
        self._thread = threading.Thread(target=self._loop, name="diffcontrol-sim", daemon=True)
        self._thread.start()
        self.submit(self._set_task, self.task).result(timeout)

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        # A running overlay job draws into the server: let it finish before the server stops.
        self._overlay_pool.shutdown(wait=True, cancel_futures=True)

    def submit(self, fn: Callable, *args) -> Future:
        """Run `fn(*args)` on the simulation thread; the future has its result or error."""
        future: Future = Future()
        if self._stop.is_set():
            future.set_exception(RuntimeError("The simulation has stopped."))
            return future
        self._commands.put((fn, args, future))
        self._wake.set()
        return future

    def sync(self, timeout: float = 30.0) -> None:
        """Wait until every command submitted so far has run (for tests)."""
        self.submit(lambda: None).result(timeout)

    # ---- commands (the panel calls these; they run on the simulation thread) -----------
    def request_task(self, task: str) -> Future:
        return self.submit(self._set_task, task)

    def request_run(self, method: str, instruction: str, embedding: np.ndarray | None) -> Future:
        return self.submit(self._start_run, method, instruction, embedding)

    def request_pause(self, paused: bool) -> Future:
        return self.submit(self._set_paused, paused)

    def request_reset(self) -> Future:
        return self.submit(self._reset)

    def request_occluded(self, occluded: bool) -> Future:
        return self.submit(self._set_occluded, occluded)

    def request_duck(self, xyz: np.ndarray, final: bool) -> Future | None:
        """Move the duck. While dragging (final=False) only the latest position is kept, so a
        fast drag cannot queue up work; the final position is applied and reported."""
        with self.lock:
            self._duck_target = np.asarray(xyz, dtype=np.float64)
        self._wake.set()
        return self.submit(self._apply_duck_target) if final else None

    def set_stream_hz(self, hz: float) -> None:
        with self.lock:
            self.rate.set_max(hz)
            self._dirty = True
        self._wake.set()

    def set_options(self, **options) -> None:
        """Set `method`, `num_samples`, `denoising_steps` or `compare` (takes effect at the
        next replan; the method at the next Run)."""
        with self.lock:
            for name, value in options.items():
                if name not in ("method", "num_samples", "denoising_steps", "compare"):
                    raise ValueError(f"Unknown session option {name!r}.")
                setattr(self, name, value)

    def readouts(self) -> Readouts:
        with self.lock:
            info = self.info or {}
            elapsed = self.steps * self.control_dt
            return Readouts(
                task=self.task,
                status=self.status,
                message=self.message,
                method=self.run.method if self.run is not None else self.method,
                hits=int(info["hits"]) if "hits" in info else None,
                duck_height=float(info["duck_height"]) if "duck_height" in info else None,
                elapsed=elapsed,
                execution_gap_cm=self.execution_gap_cm,
                latency_ms=self.latency_ms,
                realtime_factor=self.realtime_factor,
                stream_hz=0.0 if self.rate.paused else self.rate.hz,
                steps=self.steps,
                occluded=bool(getattr(self.unwrapped, "occluded", False)),
            )

    @property
    def unwrapped(self):
        return None if self.env is None else self.env.unwrapped

    @property
    def control_dt(self) -> float:
        return float(getattr(self.unwrapped, "control_dt", 0.1))

    # ---- the simulation thread ----------------------------------------------------------
    def _loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self._drain_commands()
            now = time.monotonic()
            if now >= next_tick:
                running = self.status == "running"
                period = self.control_dt if running else IDLE_DT
                with self.lock:
                    self._apply_duck_target()
                    if running:
                        self._control_step()
                        self._measure_realtime(now)
                    else:
                        self._tick_times.clear()
                self._stream()
                busy = (time.monotonic() - now) / period
                self.rate.feedback(busy, self._backlog())
                next_tick += period
                # Late (a slow replan): start again from now rather than rushing to catch up.
                next_tick = max(next_tick, time.monotonic() - 0.5 * period)
            self._wake.wait(max(0.0, next_tick - time.monotonic()))
            self._wake.clear()
        # The camera's GL context belongs to this thread: close the world here.
        with self.lock:
            if self.env is not None:
                _close(self.env)
                self.env = None

    def _drain_commands(self) -> None:
        while True:
            try:
                fn, args, future = self._commands.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                with self.lock:
                    result = fn(*args)
                    self._dirty = True
            except BaseException as exc:  # reported to the caller, never kills the thread
                future.set_exception(exc)
            else:
                future.set_result(result)

    def _stream(self) -> None:
        if self.view is None:
            return
        now = time.monotonic()
        if not (self.rate.due(now) or (self._dirty and not self.rate.paused)):
            return
        try:
            with self.lock:
                self.view.frame(self)
        except Exception:  # a broken browser connection must not stop the physics
            traceback.print_exc()
        self._dirty = False
        self.rate.sent(now)

    def _backlog(self) -> int:
        """Messages the slowest browser has not yet taken (0 if it cannot be told)."""
        server = getattr(self.view, "server", None)
        try:
            buffer = server._websock_server._broadcast_buffer  # viser internals
            cursors = list(buffer.generator_cursors.values())
            return int(buffer.message_counter - min(cursors)) if cursors else 0
        except Exception:
            return 0

    def _measure_realtime(self, now: float) -> None:
        self._tick_times.append(now)
        del self._tick_times[:-21]
        if len(self._tick_times) >= 6:
            wall = self._tick_times[-1] - self._tick_times[0]
            sim = (len(self._tick_times) - 1) * self.control_dt
            self.realtime_factor = sim / wall if wall > 0 else None

    # ---- what the commands do -----------------------------------------------------------
    def _set_task(self, task: str) -> None:
        if task not in TASK_LABELS:
            raise ValueError(f"Unknown task {task!r}; expected one of {', '.join(TASK_LABELS)}.")
        if self.env is not None:
            _close(self.env)
        self.env = None
        self.task = task
        self.run = None
        self.last_plan = None
        self.drawn_plan = None
        self.obs, self.info = None, {}
        available = self.policies.available(task, refresh=True)
        if available.get(self.method) is not None:
            self.method = next((m for m, why in available.items() if why is None), "expert")
        if task != "cosine":
            try:
                self.env = self._make_env(task)
            except Exception as exc:
                self._fail(f"could not build the {TASK_LABELS[task]} scene: {exc}")
                if self.view is not None:
                    self.view.task_changed(self)
                return
        self._reset()
        if self.view is not None:
            self.view.task_changed(self)

    def _reset(self) -> None:
        self.run = None
        self.last_plan = None
        self.drawn_plan = None
        self.steps = 0
        self.path = []
        self.execution_gap_cm = None
        self.latency_ms = None
        self.realtime_factor = None
        self._duck_target = None
        self.status, self.message = "idle", ""
        if self.env is not None:
            occluded = bool(getattr(self.unwrapped, "occluded", False))
            self.obs, self.info = self.env.reset()
            if occluded and hasattr(self.unwrapped, "set_occluded"):
                self._set_occluded(True)
            self.path = [np.asarray(self.info.get("ee_pos", self.obs["ee_pose"][:3]), dtype=float)]
        if self.view is not None:
            self.view.plan(self, None)

    def _start_run(self, method: str, instruction: str, embedding: np.ndarray | None) -> None:
        if self.env is None:
            raise RuntimeError("There is no scene to run in.")
        why = self.policies.available(self.task).get(method, "unknown method")
        if why is not None:
            raise RuntimeError(f"{METHOD_LABELS.get(method, method)} is unavailable: {why}.")
        if self.steps > 0 or self.status not in ("idle",):
            self._reset()
        run = _Run(method=method, instruction=instruction, embedding=embedding)
        if method == "expert":
            run.expert = self._make_expert(self.env)
        else:
            run.executor = self.policies.executor(self.task, method)
            run.executor.reset()
        self.run = run
        self.method = method
        self.status = "running"
        self.message = f"{METHOD_LABELS.get(method, method)} is running."

    def _set_paused(self, paused: bool) -> None:
        if paused and self.status == "running":
            self.status = "paused"
            self.message = "Paused: the world is frozen until Resume."
        elif not paused and self.status == "paused":
            self.status = "running"
            self.message = f"{METHOD_LABELS.get(self.run.method, self.run.method)} is running."

    def _set_occluded(self, occluded: bool) -> None:
        env = self.unwrapped
        if env is None or not hasattr(env, "set_occluded"):
            raise RuntimeError("This task has no camera to occlude.")
        env.set_occluded(bool(occluded))
        self.obs = _refresh_obs(self.env, self.obs)

    def _apply_duck_target(self) -> tuple[np.ndarray, bool] | None:
        target, self._duck_target = self._duck_target, None
        if target is None or self.env is None or not hasattr(self.unwrapped, "move_duck"):
            return None
        placed, clamped = self.unwrapped.move_duck(target)
        self.obs = _refresh_obs(self.env, self.obs)
        if clamped:
            self.message = "The duck was dropped outside the tank; it was put back inside."
        self._dirty = True
        return np.asarray(placed), bool(clamped)

    def _fail(self, why: str) -> None:
        self.status = f"failed: {why}"
        self.message = why

    def _control_step(self) -> None:
        run = self.run
        try:
            if run.expert is not None:
                action = run.expert(self.obs, self.info)
            else:
                if not run.pending:
                    self._replan(run)
                action = run.pending.pop(0)
            self.obs, _, terminated, truncated, self.info = self.env.step(
                np.asarray(action, dtype=np.float64)
            )
        except Exception as exc:
            traceback.print_exc()
            self.status = f"error: {type(exc).__name__}: {exc}"
            self.message = self.status
            return
        self.steps += 1
        if "ee_pos" in self.info:
            self.path.append(np.asarray(self.info["ee_pos"], dtype=float))
            del self.path[:-600]
        if self.info.get("success"):
            self.status = "success"
            self.message = f"Success after {self.steps * self.control_dt:.1f} s."
        elif terminated or truncated:
            why = self.info.get("failure") or ("time limit" if truncated else "episode ended")
            self._fail(why)

    def _replan(self, run: _Run) -> None:
        """Plan the next window (blocking: its actions run next) and start the overlay job.

        Only the executed window is sampled here; the other N - 1 windows and the Compare
        policy's N are sampled on the overlay thread from the same observation, so drawing
        more samples never slows the control loop."""
        executor = run.executor
        executor.denoising_steps = self.steps_for(executor)
        obs = self._policy_obs(self.obs, run.embedding)
        prev = None if executor.prev_window is None else np.array(executor.prev_window)
        actions = executor.act(obs, num_samples=1)
        run.pending = [np.asarray(a) for a in actions]
        self.latency_ms = float(executor.last_latency_ms)
        window = np.array(executor.last_window)
        h = executor.execution_horizon
        if prev is not None and prev.shape[0] > h:
            # Where the new window starts vs. where the previous one said to be now.
            self.execution_gap_cm = float(np.linalg.norm(window[0, :3] - prev[h, :3]) * 100.0)
        plan = Plan(method=run.method, samples=window[None], prev_window=prev, step=self.steps)
        self.last_plan = plan
        n = max(1, int(self.num_samples))
        other = compare_partner(run.method) if self.compare else None
        if other is not None and self.policies.available(self.task).get(other) is not None:
            other = None
        if n == 1 and other is None:
            self.drawn_plan = plan
            if self.view is not None:
                self.view.plan(self, plan)
            return
        # The full set replaces what is drawn when the overlay thread has it.
        with self._overlay_lock:
            self._overlay_request = (run, plan, obs, prev, n, other)
            if self._overlay_busy:
                return
            self._overlay_busy = True
        self._overlay_pool.submit(self._overlay_worker)

    def _overlay_worker(self) -> None:
        """On the overlay thread: serve the newest request until none is left. When sampling
        is slower than replanning, replans in between are skipped, never queued up."""
        while True:
            with self._overlay_lock:
                request, self._overlay_request = self._overlay_request, None
                if request is None:
                    self._overlay_busy = False
                    return
            try:
                self._sample_overlay(*request)
            except Exception:
                traceback.print_exc()

    def _sample_overlay(
        self, run: _Run, plan: Plan, obs: dict, prev, n: int, other: str | None
    ) -> None:
        """The rest of the running policy's samples and Compare's, from the replan's
        observation and previous window; then the plan is drawn (all of it from that replan)."""
        more = None
        if n > 1:
            more = self._overlay_executor(run.method, run.executor).sample(
                obs, n - 1, prev_window=prev
            )
        compare = None
        if other is not None:
            try:
                source = self.policies.executor(self.task, other)
                compare = self._overlay_executor(other, source).sample(obs, n, prev_window=prev)
            except Exception as exc:
                self.message = f"Compare: {METHOD_LABELS[other]} failed ({exc})."
        with self.lock:
            if self.run is not run:
                return  # reset or another run since: nothing of this belongs on screen
            if more is not None:
                plan.samples = np.concatenate([plan.samples, more], axis=0)
            if compare is not None:
                plan.compare_method, plan.compare_samples = other, compare
            self.drawn_plan = plan
            if self.view is not None:
                self.view.plan(self, plan)

    def _overlay_executor(self, method: str, source):
        """A second executor around the same policy weights, for the overlay thread: its own
        random generator and no state, so it never disturbs the executor that drives the arm.
        `sample(obs, N, prev_window=None)` on it means "no history", as at an episode start."""
        from policy.runner import WindowExecutor

        key = (self.task, method, id(source.policy))
        executor = self._overlay_executors.get(key)
        if executor is None:
            executor = WindowExecutor(source.policy, device=source.device)
            self._overlay_executors[key] = executor
        executor.denoising_steps = self.steps_for(source)
        return executor

    def steps_for(self, executor) -> int | None:
        """The `Denoising steps` setting, within what the executor's policy was trained with
        (None: the policy's own default)."""
        if self.denoising_steps is None:
            return None
        options = getattr(executor.policy, "options", None)
        most = getattr(options, "num_train_timesteps", None)
        return (
            int(self.denoising_steps) if most is None else min(int(self.denoising_steps), int(most))
        )


def _refresh_obs(env, obs):
    """The observation after a perturbation, without stepping (re-renders the camera)."""
    unwrapped = env.unwrapped
    for name in ("observe", "get_obs", "_observation"):
        fn = getattr(unwrapped, name, None)
        if callable(fn):
            return fn()
    return obs


def _close(env) -> None:
    try:
        env.close()
    except Exception:
        traceback.print_exc()
