"""The one simulation a demo server shares between all its browser tabs.

Data flows one way. A background thread (the simulation loop) owns the environment (MuJoCo
data and the camera's GL context belong to the thread that made them) and advances the run's
`app.episode.Episode` one control step per tick, in real time. Each tick it publishes one
immutable `Frame` (`app/web/frame.py`); the view only draws frames, at a rate that follows
what the browsers actually draw. The panel talks to the loop only through `submit` (a command
queued for the loop's thread, with a future) and `set_options` (a new immutable `Options`).
The windows a person sees but the arm does not execute are sampled on the overlay sampler's
thread (`app/web/sampler.py`), never on viser's callback threads or in the control loop.
"""

from __future__ import annotations

import queue
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from app import catalogue
from app.episode import Episode, ExpertDriver, PolicyDriver, SamplerSettings
from app.web.frame import Frame, Plan, frozen
from app.web.policies import COMPARE_METHODS, METHOD_LABELS, PolicyBook, compare_partner
from app.web.sampler import OverlayRequest, OverlaySampler, clamp_denoising
from app.web.streaming import BrowserReports, StreamRate
from app.web.tasks import TASKS, failure_reason

#: Ticks of the thread while no run is going: commands and drags still show promptly.
IDLE_DT = 0.05
#: Below this real-time factor the page says the world runs slow and what would help.
SLOW_REALTIME = 0.9
#: Points of the executed path kept (60 s at 10 Hz).
PATH_POINTS = 600
#: Slider bounds shared by the panel's widgets and the server-side checks.
MAX_SAMPLES = 32
MAX_DENOISING_STEPS = 100


@dataclass(frozen=True)
class Options:
    """What the panel has set (replaced as a whole, never changed in place).

    Attributes:
        method: the policy the next Run starts.
        num_samples: windows sampled and drawn per replan (the first is executed).
        denoising_steps: inference steps of the diffusion methods (None: each policy's own).
        compare: also sample another method at each replan.
        compare_with: the method Compare samples (None, or the running method itself: its
            default partner, `app.web.policies.compare_partner`).
    """

    method: str
    num_samples: int = 8
    denoising_steps: int | None = None
    compare: bool = True
    compare_with: str | None = None

    def __post_init__(self) -> None:
        if self.method not in METHOD_LABELS:
            raise ValueError(f"Unknown method {self.method!r}.")
        if not 1 <= int(self.num_samples) <= MAX_SAMPLES:
            raise ValueError(f"Samples should be 1 to {MAX_SAMPLES}, got {self.num_samples}.")
        steps = self.denoising_steps
        if steps is not None and not 1 <= int(steps) <= MAX_DENOISING_STEPS:
            raise ValueError(f"Denoising steps should be 1 to {MAX_DENOISING_STEPS}, got {steps}.")
        if self.compare_with is not None and self.compare_with not in COMPARE_METHODS:
            raise ValueError(
                f"Compare with {self.compare_with!r}? Expected one of {', '.join(COMPARE_METHODS)}."
            )

    def partner(self, running: str) -> str:
        """The method Compare samples beside `running`."""
        if self.compare_with is None or self.compare_with == running:
            return compare_partner(running)
        return self.compare_with


class View(Protocol):
    """The drawing side (called on the simulation thread)."""

    def world_changed(self, task: str, model) -> None:
        """A new world (a task change): `model` is its MjModel, None for the cosine toy."""

    def draw(self, frame: Frame) -> None: ...

    def backlog(self) -> int:
        """Messages the slowest connected page has not yet been sent."""


def default_make_env(task: str):
    return catalogue.task(task).make_env()


def default_expert(env) -> Callable:
    import scenes

    return scenes.expert(env)


class _FixedEmbedding:
    """An encoder that returns the embedding the instruction gate already computed."""

    def __init__(self, embedding: np.ndarray) -> None:
        self.embedding = np.asarray(embedding, dtype=np.float32)

    def encode(self, texts):
        return np.stack([self.embedding for _ in texts])


@dataclass
class _Run:
    id: int
    method: str
    episode: Episode
    executor: Any = None  # the running policy's executor (None for the expert)


class Session:
    """The shared simulation.

    Args:
        task: "duck", "drum" or "cosine".
        policies: which policies exist and their executors.
        view: the drawing side; None draws nothing (used by tests of the session alone).
        stream_hz: most frames per second sent to browsers; 0 pauses streaming.
        make_env: `make_env(task) -> gymnasium.Env`.
        expert: `expert(env) -> callable(obs, info) -> action`, `scenes.expert` by default.
        wait_for_overlays: the world waits at each replan until the extra samples are drawn
            (screenshots and figures: the windows start where the tool is). Off in the demo:
            the world never waits for what it does not execute.
        pause_when: `pause_when(plan, info) -> bool`, checked when a replan's windows are
            complete; True pauses the world there (scripts that stop at a moment).
        asynchronous: replan without waiting (`app.episode`'s asynchronous replanning: the
            next window samples on the executor's worker while the current one runs, so the
            world never waits for the policy). Default: on, except with `wait_for_overlays`
            (screenshots: synchronous windows do not depend on how fast the machine is).
    """

    def __init__(
        self,
        task: str,
        policies: PolicyBook | None = None,
        view: View | None = None,
        stream_hz: float = 10.0,
        make_env: Callable = default_make_env,
        expert: Callable = default_expert,
        wait_for_overlays: bool = False,
        pause_when: Callable | None = None,
        asynchronous: bool | None = None,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"Unknown task {task!r}; expected one of {', '.join(TASKS)}.")
        self.policies = policies or PolicyBook()
        self.view = view
        self.rate = StreamRate(stream_hz)
        self.browsers = BrowserReports()
        self.sampler = OverlaySampler(make_executor=_overlay_executor)
        self._make_env = make_env
        self._make_expert = expert
        self.wait_for_overlays = wait_for_overlays
        self.asynchronous = (not wait_for_overlays) if asynchronous is None else asynchronous
        self.pause_when = pause_when
        self._waiting_for: int | None = None  # the run whose overlay the world waits for
        self._commands: queue.Queue[tuple[Callable, tuple, Future]] = queue.Queue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._duck_target: tuple[np.ndarray, Future | None] | None = None
        self._duck_lock = threading.Lock()
        self._options_lock = threading.Lock()
        self._dirty = True

        self.options = Options(method=_first_method(self.policies.available(task), task))
        # Everything below is the simulation thread's (read by tests after `sync`).
        self.task = task
        self.env = None
        self.world = 0
        self.obs: dict[str, np.ndarray] | None = None
        self.info: dict[str, Any] = {}
        self.status = "idle"
        self.message = ""
        self.run: _Run | None = None
        self._run_ids = 0
        self.seed = 0
        self.steps = 0
        self.plan: Plan | None = None  # the newest complete replan, drawn
        self.path: list[np.ndarray] = []
        self.execution_gap_cm: float | None = None
        self.latency_ms: float | None = None
        self.delay_steps: int | None = None
        self.replans = 0
        self.late_windows = 0
        self.realtime_factor: float | None = None
        self.occlude_wanted = False
        self._moved_duck: np.ndarray | None = None
        self._image: np.ndarray | None = None
        self._image_source: np.ndarray | None = None
        self._tick_times: list[float] = []
        self._seq = 0
        self._sent_seq = 0  # the last frame handed to the view (the pages' markers carry it)
        #: The newest published frame (the panel's callbacks read it, never the env).
        self.frame = Frame(
            seq=0, world=0, task=task, method=self.options.method, status="idle", message=""
        )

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
        self.sampler.stop()

    def submit(self, fn: Callable, *args) -> Future:
        """Run `fn(*args)` on the simulation thread; the future has its result or error."""
        future: Future = Future()
        if self._stop.is_set():
            future.set_exception(RuntimeError("The simulation has stopped."))
            return future
        self._commands.put((fn, args, future))
        self._wake.set()
        return future

    def sync(self, timeout: float = 30.0) -> Frame:
        """Wait until every command submitted so far has run and a frame is published after
        them; returns that frame."""
        return self.submit(self._publish_now).result(timeout)

    # ---- commands (the panel calls these; they run on the simulation thread) -----------
    def request_task(self, task: str) -> Future:
        return self.submit(self._set_task, task)

    def request_run(self, method: str, instruction: str, embedding: np.ndarray | None) -> Future:
        return self.submit(self._start_run, method, instruction, embedding)

    def request_pause(self, paused: bool) -> Future:
        return self.submit(self._set_paused, paused)

    def request_reset(self, seed: int | None = None) -> Future:
        """A new episode (the next seed, or `seed`)."""
        return self.submit(self._reset, True, seed)

    def request_occluded(self, occluded: bool) -> Future:
        return self.submit(self._set_occluded, occluded)

    def request_duck(self, xyz: np.ndarray, final: bool) -> Future | None:
        """Move the duck. While dragging (final=False) only the latest position is kept, so a
        fast drag cannot queue up work; the final position's future says where it went."""
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.shape != (3,) or not np.all(np.isfinite(xyz)):
            raise ValueError("The duck's position must be 3 finite numbers.")
        future: Future | None = Future() if final else None
        with self._duck_lock:
            self._duck_target = (xyz, future)
        self._wake.set()
        return future

    def set_stream_hz(self, hz: float) -> None:
        self.rate.set_max(hz)
        self._dirty = True
        self._wake.set()

    def set_options(self, **changes) -> Options:
        """Replace `method`, `num_samples`, `denoising_steps`, `compare` or `compare_with`
        (checked; takes effect at the next replan, the method at the next Run). Raises
        ValueError."""
        unknown = set(changes) - {
            "method",
            "num_samples",
            "denoising_steps",
            "compare",
            "compare_with",
        }
        if unknown:
            raise ValueError(f"Unknown session option {sorted(unknown)[0]!r}.")
        with self._options_lock:  # two tabs' changes at once: neither is lost
            self.options = replace(self.options, **changes)
        self._dirty = True
        return self.options

    @property
    def control_dt(self) -> float:
        return 0.1 if self.env is None else float(self.env.unwrapped.control_dt)

    # ---- the simulation thread ----------------------------------------------------------
    def _loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self._drain_commands()
            now = time.monotonic()
            if now >= next_tick:
                running = self.status == "running"
                period = self.control_dt if running else IDLE_DT
                self._apply_duck_target()
                self._take_overlay()
                if running and self._waiting_for is None:
                    self._control_step()
                    self._measure_realtime(now)
                else:
                    self._tick_times.clear()
                frame = self._publish()
                self._stream(frame)
                busy = (time.monotonic() - now) / period
                self.rate.feedback(busy, self._backlog(), self.browsers.slowest(), self._sent_seq)
                next_tick += period
                # Late (a slow replan): start again from now rather than rushing to catch up.
                next_tick = max(next_tick, time.monotonic() - 0.5 * period)
            self._wake.wait(max(0.0, next_tick - time.monotonic()))
            self._wake.clear()
        # The camera's GL context belongs to this thread: close the world here.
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
                result = fn(*args)
                self._dirty = True
            except BaseException as exc:  # reported to the caller, never kills the thread
                future.set_exception(exc)
            else:
                future.set_result(result)

    def _stream(self, frame: Frame) -> None:
        if self.view is None:
            return
        now = time.monotonic()
        if not (self.rate.due(now) or (self._dirty and not self.rate.paused)):
            return
        try:
            self.view.draw(frame)
        except Exception:  # a broken browser connection must not stop the physics
            traceback.print_exc()
        self._sent_seq = frame.seq
        self._dirty = False
        self.rate.sent(now)

    def _backlog(self) -> int:
        return 0 if self.view is None else self.view.backlog()

    def _measure_realtime(self, now: float) -> None:
        self._tick_times.append(now)
        del self._tick_times[:-21]
        if len(self._tick_times) >= 6:
            wall = self._tick_times[-1] - self._tick_times[0]
            sim = (len(self._tick_times) - 1) * self.control_dt
            self.realtime_factor = sim / wall if wall > 0 else None

    # ---- frames -------------------------------------------------------------------------
    def _publish_now(self) -> Frame:
        frame = self._publish()
        if self.view is not None and not self.rate.paused:
            self.view.draw(frame)
            self._sent_seq = frame.seq
        return frame

    def _publish(self) -> Frame:
        """Build this tick's frame from the loop's state (copies only)."""
        self._seq += 1
        env = None if self.env is None else self.env.unwrapped
        info = self.info or {}
        xpos = xquat = duck = None
        if env is not None:
            xpos, xquat = frozen(env.data.xpos), frozen(env.data.xquat)
            if catalogue.task(self.task).movable_duck:
                duck = frozen(env.duck_pos)
        method = self.run.method if self.run is not None else self.options.method
        self.frame = Frame(
            seq=self._seq,
            world=self.world,
            episode=self.seed,
            task=self.task,
            method=method,
            status=self.status,
            message=self.message,
            hint=self._hint(),
            steps=self.steps,
            elapsed=self.steps * self.control_dt,
            hits=int(info["hits"]) if "hits" in info else None,
            target_hits=int(info["target_hits"]) if "target_hits" in info else None,
            duck_height=float(info["duck_height"]) if "duck_height" in info else None,
            execution_gap_cm=self.execution_gap_cm,
            latency_ms=self.latency_ms,
            delay_steps=self.delay_steps,
            asynchronous=self.asynchronous,
            replans=self.replans,
            late_windows=self.late_windows,
            realtime_factor=self.realtime_factor,
            stream_hz=0.0 if self.rate.paused else self.rate.hz,
            browser_hz=self.rate.browser_hz,
            occluded=bool(env.occluded) if env is not None else False,
            xpos=xpos,
            xquat=xquat,
            duck_pos=duck,
            target=frozen(info.get("target_pos")),
            workspace=None if env is None else frozen(env.workspace),
            image=self._image,
            path=frozen(np.array(self.path[-300:]).reshape(-1, 3)),
            plan=self.plan,
            running=self.status in ("running", "paused"),
            options=self.options,
        )
        return self.frame

    def _hint(self) -> str:
        """What the page says when the world or the page cannot keep up, and what helps."""
        lines = []
        rtf = self.realtime_factor
        if self.status == "running" and self.asynchronous and self.replans >= 4:
            if self.late_windows * 4 > self.replans:
                lines.append(
                    f"{self.late_windows} of {self.replans} windows came late (a replan takes "
                    f"{self.latency_ms:.0f} ms, longer than what is left of the window being "
                    "executed): the arm held still while it waited. Fewer **Samples**, "
                    "**Compare** off or fewer **Denoising steps** help; so does a quieter "
                    "machine."
                )
        if self.status == "running" and rtf is not None and rtf < SLOW_REALTIME:
            latency = (
                "" if self.latency_ms is None else f" (a replan takes {self.latency_ms:.0f} ms)"
            )
            lines.append(
                f"The world runs at {rtf:.2f}x real time: the policy is slower than the "
                f"robot{latency}. Fewer **Samples**, **Compare** off or fewer **Denoising "
                "steps** help; so does a quieter machine."
            )
        if self.rate.limited_by == "browser" and self.rate.browser_hz is not None:
            lines.append(
                f"Your browser draws {self.rate.browser_hz:.1f} frames/s, so the page is sent "
                f"{self.rate.hz:.1f} frames/s (the world itself is not slowed). A browser with "
                "GPU rendering, or `diffcontrol demo --stream-hz 2`, helps."
            )
        return "\n\n".join(lines)

    def _refresh_image(self) -> None:
        """The camera frame the policy sees now (re-rendered after a perturbation)."""
        if self.env is None:
            self._image = None
            return
        image = self.env.unwrapped.observe()["image"]
        if image is not None:
            self._image_source = None
            self._image = frozen(image)

    def _set_image_from(self, obs: dict) -> None:
        # Between replans the env hands back the same array (the last rendered frame).
        image = obs.get("image")
        if image is not None and image is not self._image_source:
            self._image_source = image
            self._image = frozen(image)

    # ---- what the commands do -----------------------------------------------------------
    def _set_task(self, task: str) -> None:
        if task not in TASKS:
            raise ValueError(f"Unknown task {task!r}; expected one of {', '.join(TASKS)}.")
        if self.env is not None:
            _close(self.env)
        self.env = None
        self.task = task
        self.world += 1
        self.run = None
        self.obs, self.info = None, {}
        available = self.policies.available(task, refresh=True)
        if available.get(self.options.method) is not None or task == "cosine":
            self.options = replace(self.options, method=_first_method(available, task))
        model = None
        if catalogue.task(task).simulated:
            try:
                self.env = self._make_env(task)
                model = self.env.unwrapped.model
            except Exception as exc:
                self._clear_episode()
                self.status = f"failed: could not build the {TASKS[task].label} scene: {exc}"
                self.message = self.status
                if self.view is not None:
                    self.view.world_changed(task, None)
                return
        self._reset(new_seed=False)
        if self.view is not None:
            self.view.world_changed(task, model)

    def _clear_episode(self) -> None:
        self.run = None
        self._waiting_for = None
        self.plan = None
        self.steps = 0
        self.path = []
        self.execution_gap_cm = None
        self.latency_ms = None
        self.delay_steps = None
        self.replans = 0
        self.late_windows = 0
        self.realtime_factor = None
        self.status, self.message = "idle", ""

    def _reset(self, new_seed: bool = True, seed: int | None = None) -> None:
        """A new episode: a new world (new seed), no windows, the camera clear."""
        self._clear_episode()
        self._moved_duck = None
        self.occlude_wanted = False
        with self._duck_lock:
            self._duck_target = None
        if seed is not None:
            self.seed = int(seed)
        elif new_seed:
            self.seed += 1
        if self.env is not None:
            self.obs, self.info = self.env.reset(seed=self.seed)
            self.env.unwrapped.set_occluded(False)
            self._refresh_image()
            self.path = [np.asarray(self.info["ee_pos"], dtype=float)]

    def _start_run(self, method: str, instruction: str, embedding: np.ndarray | None) -> None:
        if self.env is None:
            raise RuntimeError("There is no scene to run in.")
        why = self.policies.available(self.task).get(method, "unknown method")
        if why is not None:
            raise RuntimeError(f"{METHOD_LABELS.get(method, method)} is unavailable: {why}.")
        executor = None
        if method == "expert":
            driver = ExpertDriver(self._make_expert)
        else:
            executor = self.policies.executor(self.task, method)
            driver = PolicyDriver(executor, self._sampler_settings(executor))
        occlude, moved = self.occlude_wanted, self._moved_duck
        if self.status != "idle" or self.steps > 0:
            self._reset()  # a run already went in this world: a new episode
            occlude, moved = False, None
        encoder = None if embedding is None else _FixedEmbedding(embedding)
        episode = Episode(
            self.env,
            driver,
            self.seed,
            instruction=instruction,
            encoder=encoder,
            ground=embedding is None,  # the panel's embedding is of the grounded instruction
            asynchronous=self.asynchronous,
        )
        # What the person set up before pressing Run carries into the episode.
        if moved is not None:
            episode.move_duck(moved)
        if occlude:
            episode.set_occluded(True)
        self._clear_episode()
        self.occlude_wanted = occlude
        self._moved_duck = moved
        self.obs, self.info = episode.obs, episode.info
        self._refresh_image()
        self.path = [np.asarray(self.info["ee_pos"], dtype=float)]
        self._run_ids += 1
        self.sampler.reseed(self.seed)
        self.run = _Run(id=self._run_ids, method=method, episode=episode, executor=executor)
        self.status = "running"
        self.message = f"{METHOD_LABELS[method]} is running."

    def _sampler_settings(self, executor) -> SamplerSettings:
        steps = clamp_denoising(executor.policy, self.options.denoising_steps)
        return SamplerSettings(denoising_steps=steps, num_samples=1)

    def _set_paused(self, paused: bool) -> None:
        if paused and self.status == "running":
            self.status = "paused"
            self.message = "Paused: the world is frozen until Resume."
        elif not paused and self.status == "paused":
            self.status = "running"
            self.message = f"{METHOD_LABELS[self.run.method]} is running."

    def _set_occluded(self, occluded: bool) -> None:
        if self.env is None:
            raise RuntimeError("This task has no camera to occlude.")
        self.occlude_wanted = bool(occluded)
        if self.run is not None and self.status in ("running", "paused"):
            self.run.episode.set_occluded(bool(occluded))
        else:
            self.env.unwrapped.set_occluded(bool(occluded))
        self._refresh_image()

    def _apply_duck_target(self) -> None:
        with self._duck_lock:
            target, self._duck_target = self._duck_target, None
        if target is None:
            return
        xyz, future = target
        try:
            if self.env is None or not catalogue.task(self.task).movable_duck:
                raise RuntimeError(f"The {TASKS[self.task].label} has no duck to move.")
            if self.run is not None and self.status in ("running", "paused"):
                placed, clamped = self.run.episode.move_duck(xyz)
            else:
                placed, clamped = self.env.unwrapped.move_duck(xyz)
                self._moved_duck = np.asarray(placed)
            self._refresh_image()
            if clamped:
                self.message = "The duck was dropped outside the tank; it was put back inside."
            self._dirty = True
        except Exception as exc:
            if future is not None:
                future.set_exception(exc)
            return
        if future is not None:
            future.set_result((np.asarray(placed), bool(clamped)))

    def _control_step(self) -> None:
        run = self.run
        info_before = self.info
        try:
            event = run.episode.step()
        except Exception as exc:
            traceback.print_exc()
            self.status = f"error: {type(exc).__name__}: {exc}"
            self.message = self.status
            return
        self.obs, self.info = event.obs, event.info
        self._set_image_from(event.obs)
        self.steps = event.step
        self.path.append(np.asarray(event.info["ee_pos"], dtype=float))
        del self.path[:-PATH_POINTS]
        if event.replanned and event.plan is not None and event.plan.window is not None:
            self._replanned(run, event.plan, info_before)
        if event.execution_gap_cm is not None:
            self.execution_gap_cm = float(event.execution_gap_cm)
        if event.info.get("success"):
            self.status = "success"
            self.message = f"Success after {self.steps * self.control_dt:.1f} s."
        elif event.done:
            truncated = event.info.get("failure") == "time limit"
            why = failure_reason(self.task, event.info, truncated)
            self.status = f"failed: {why}"
            self.message = f"Failed: {why}."

    def _replanned(self, run: _Run, plan, info_before: dict) -> None:
        """A new window: show it at once if nothing else is asked, else have the sampler
        draw the rest (N - 1 more, Compare's N) and show the complete set when it is ready."""
        self.latency_ms = float(plan.latency_ms)
        self.replans += 1
        if run.episode.asynchronous:
            # The world never waits: a window is late if it came after the one being executed
            # ran out (the arm held its last action meanwhile).
            self.delay_steps = int(plan.delay_steps)
            self.late_windows = run.episode.late_windows
        elif self.latency_ms > 1000.0 * self.control_dt:
            # The world waits for the executed window: one that takes longer than a control
            # tick came late (the robot would have stood still that long).
            self.late_windows += 1
        target = info_before.get("target_pos")
        drawn = Plan(
            method=run.method,
            samples=frozen(np.asarray(plan.window)[None]),
            prev_window=frozen(plan.prev_window),
            step=plan.step,
            target=frozen(target),
            complete=False,
            delay_steps=int(plan.delay_steps),
        )
        options = self.options
        # The next replan samples with the panel's newest settings.
        run.episode.driver.sampler = self._sampler_settings(run.executor)
        other = options.partner(run.method) if options.compare else None
        if other is not None and self.policies.available(self.task).get(other) is not None:
            other = None
        compare = None
        if other is not None:
            try:
                compare = self.policies.executor(self.task, other)
            except Exception as exc:
                self.message = f"Compare: {METHOD_LABELS[other]} failed ({exc})."
                other = None
        if options.num_samples <= 1 and other is None:
            self._show_plan(replace(drawn, complete=True))
            return
        if self.wait_for_overlays:
            self._waiting_for = run.id
        self.sampler.request(
            OverlayRequest(
                run_id=run.id,
                plan=drawn,
                observation=plan.observation,
                more=options.num_samples - 1,
                policy=run.executor,
                compare_method=other,
                compare=compare,
                denoising_steps=options.denoising_steps,
            )
        )

    def _take_overlay(self) -> None:
        result = self.sampler.take()
        if result is not None:
            run_id, plan = result
            if self.run is not None and self.run.id == run_id:
                self._waiting_for = None
                self._show_plan(plan)
        error = self.sampler.take_error()
        if error is not None:
            self._waiting_for = None
            self.message = error

    def _show_plan(self, plan: Plan) -> None:
        self.plan = plan
        if self.pause_when is not None and self.status == "running":
            if self.pause_when(plan, self.info):
                self._set_paused(True)


def _overlay_executor(source):
    """The overlay sampler's executor around `source`'s weights: it shares `source`'s fast
    path (`policy.fast`, built once per checkpoint) unless the policy keeps per-call state
    (BID's decisions), where the sampler's own default is used."""
    from app.web import sampler as overlay
    from policy.runner import WindowExecutor

    if source.sampler is source.policy or hasattr(source.policy, "last_decision"):
        return overlay._stateless_executor(source)
    return WindowExecutor(source.policy, device=source.device, seed=0, sampler=source.sampler)


def _first_method(available: dict[str, str | None], task: str) -> str:
    """The method the page opens with: Diff-Control if it can run, else the first that can
    (the expert on the robot tasks)."""
    for method in ("diff_control", "diffusion_policy", *METHOD_LABELS):
        if available.get(method) is None and (method != "expert" or task != "cosine"):
            return method
    return "diff_control" if task == "cosine" else "expert"


def _close(env) -> None:
    try:
        env.close()
    except Exception:
        traceback.print_exc()
