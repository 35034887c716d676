"""The overlay sampler: the windows a person sees but the arm does not execute.

Only the executed window blocks the control loop. The other N - 1 samples of the running
policy, and with `Compare` the other diffusion method's N, are drawn here on one worker
thread, from the replan's observation and previous window, with executors of their own (their
own random generator, no state), so drawing more samples never slows the world or disturbs
the executor that drives the arm. When sampling is slower than replanning, requests in between
are skipped, never queued: the newest request wins. Results go to a mailbox the simulation
thread empties (`take`); nothing here draws.

The cosine toy's samples are jobs on the same worker (`submit`), so no sampling runs on
viser's callback threads.

A method that picks its window among candidates (BID, `policy.bid.BidPolicy`) records its last
decision on its sampler (`last_decision`). For the running one, the decision that produced the
executed window is taken on the simulation thread when the request is made (before anything
else can sample) and its N candidates, ranked, become the plan's windows, with a `Selection`
saying which were kept; no extra sample is drawn for it. A Compare partner that picks is asked
for one decision here, shown the same way. The worker's executors of such a method have a
policy object of their own (the same weights), so its decisions never overwrite the running
executor's.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.web.frame import Plan, Selection


@dataclass(frozen=True)
class OverlayRequest:
    """What to sample for one replan.

    Attributes:
        run_id: the run it belongs to (a result of an older run is dropped).
        plan: the replan with its executed window.
        observation: the policy's observation dict at the replan.
        more: extra samples of the running policy (N - 1).
        policy: the running policy's `WindowExecutor` (its weights are shared, not its state).
        compare_method, compare: the other method and its executor, or None.
        denoising_steps: inference steps (None: each policy's own).
    """

    run_id: int
    plan: Plan
    observation: dict[str, np.ndarray]
    more: int
    policy: Any
    compare_method: str | None = None
    compare: Any = None
    denoising_steps: int | None = None


def clamp_denoising(policy, steps: int | None) -> int | None:
    """`steps` within what `policy` was trained with (None: the policy's own default)."""
    if steps is None:
        return None
    most = getattr(getattr(policy, "options", None), "num_train_timesteps", None)
    return int(steps) if most is None else max(1, min(int(steps), int(most)))


def previous_for(window: np.ndarray | None, h: int, executor) -> np.ndarray | None:
    """The running policy's previous window (generated h steps ago) as `executor`'s policy
    reads one.

    Both windows start at the same step (t - h) when the two policies share h, so a policy
    planning fewer steps reads the first W of them, and one planning more reads them with the
    last action held over the steps they do not reach (the duck's Diff-Control plans 24 steps,
    its Compare partner Diffusion Policy 16). A policy with another h reads none: its own
    previous window would start at another step."""
    if window is None:
        return None
    cfg = executor.config
    if cfg.execution_horizon != h:
        return None
    if len(window) >= cfg.window:
        return np.array(window[: cfg.window])
    held = np.repeat(window[-1:], cfg.window - len(window), axis=0)
    return np.concatenate([window, held], axis=0)


class OverlaySampler:
    """One worker thread, newest job first.

    Args:
        make_executor: `make_executor(source_executor) -> WindowExecutor` around the same
            weights; the default builds `policy.runner.WindowExecutor(source.policy)`.
    """

    def __init__(self, make_executor: Callable | None = None) -> None:
        self._make_executor = make_executor or _stateless_executor
        self._executors: dict[int, Any] = {}
        self._seed = 0
        self._cond = threading.Condition()
        self._jobs: dict[str, Callable[[], None]] = {}
        self._result: tuple[int, Plan] | None = None
        self._error: str | None = None
        self._stop = False
        self.busy = False
        self._thread = threading.Thread(target=self._work, name="diffcontrol-sampler", daemon=True)
        self._thread.start()

    # ---- the robot tasks' overlays ------------------------------------------------------
    def request(self, request: OverlayRequest) -> None:
        """Sample for `request` when the worker is free (replacing an older overlay job).

        Called on the simulation thread right after the replan: the running policy's decision
        (if it picks among candidates) is taken here, while it is the executed window's."""
        decision = last_decision(request.policy)
        self.submit("overlay", lambda: self._sample(request, decision))

    def reseed(self, seed: int) -> None:
        """Seed the extra samples' generators (at each Run: the same episode seed gives the
        same drawn windows). Queued on the worker, before any overlay of the new run."""

        def job() -> None:
            self._seed = int(seed)
            for executor in self._executors.values():
                executor.reset(seed=self._seed)

        self.submit("reseed", job)

    def take(self) -> tuple[int, Plan] | None:
        """The newest finished (run id, complete plan), once; None if there is none."""
        with self._cond:
            result, self._result = self._result, None
            return result

    def take_error(self) -> str | None:
        with self._cond:
            error, self._error = self._error, None
            return error

    def _sample(self, req: OverlayRequest, decision=None) -> None:
        # Writable copies: torch warns about read-only arrays (the plan's are frozen).
        prev = None if req.plan.prev_window is None else np.array(req.plan.prev_window)
        more = candidates = selection = None
        if decision is not None:
            candidates, selection = ranked_candidates(decision)
            if not np.array_equal(candidates[0], req.plan.samples[0]):
                candidates = selection = None  # not the decision of the executed window
        if candidates is None and req.more > 0:
            executor = self._executor(req.policy)
            more = executor.sample(
                req.observation,
                req.more,
                prev_window=prev,
                denoising_steps=clamp_denoising(executor.policy, req.denoising_steps),
            )
        compare = compare_selection = None
        if req.compare is not None:
            executor = self._executor(req.compare)
            picks = hasattr(executor.sampler, "last_decision")
            try:
                compare = executor.sample(
                    req.observation,
                    1 if picks else req.more + 1,  # one decision shows all its candidates
                    prev_window=previous_for(prev, req.policy.execution_horizon, executor),
                    denoising_steps=clamp_denoising(executor.policy, req.denoising_steps),
                )
                if picks and executor.sampler.last_decision is not None:
                    compare, compare_selection = ranked_candidates(executor.sampler.last_decision)
            except Exception as exc:  # the run goes on without Compare's windows
                with self._cond:
                    self._error = f"Compare could not sample ({exc})."
        plan = req.plan.with_samples(
            more,
            req.compare_method,
            compare,
            candidates=candidates,
            selection=selection,
            compare_selection=compare_selection,
        )
        with self._cond:
            self._result = (req.run_id, plan)

    def _executor(self, source):
        key = id(source.policy)
        executor = self._executors.get(key)
        if executor is None:
            executor = self._make_executor(source)
            executor.reset(seed=self._seed)
            self._executors[key] = executor
        return executor

    # ---- any job ------------------------------------------------------------------------
    def submit(self, key: str, job: Callable[[], None]) -> None:
        """Run `job()` on the worker; a job of the same `key` not yet started is replaced."""
        with self._cond:
            if self._stop:
                return
            self._jobs[key] = job
            self._cond.notify()

    def idle(self, timeout: float = 60.0) -> bool:
        """Wait until no job is queued or running (for tests); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._jobs and not self.busy, timeout)

    def stop(self, timeout: float = 30.0) -> None:
        with self._cond:
            self._stop = True
            self._jobs.clear()
            self._cond.notify_all()
        self._thread.join(timeout)

    def _work(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._jobs or self._stop)
                if self._stop:
                    return
                key = next(iter(self._jobs))
                job = self._jobs.pop(key)
                self.busy = True
            try:
                job()
            except Exception:
                traceback.print_exc()
            finally:
                with self._cond:
                    self.busy = False
                    self._cond.notify_all()


def last_decision(executor):
    """The last decision of an executor whose sampler picks among candidates (BID's
    `last_decision`: candidates (B, N, W, A), order (B, N), kept (B, K)), else None."""
    return getattr(getattr(executor, "sampler", None), "last_decision", None)


def ranked_candidates(decision, row: int = 0) -> tuple[np.ndarray, Selection]:
    """(N, W, A) the candidates of decision `row` in rank order (the executed one first, then
    the other kept ones), and the `Selection` that says how many were kept."""
    order = np.asarray(decision.order[row].cpu(), dtype=np.int64)
    windows = np.asarray(decision.candidates[row].cpu(), dtype=np.float32)[order]
    kept = int(decision.kept.shape[1])
    return windows, Selection(kept=min(kept, len(order)), order=tuple(int(i) for i in order))


def _stateless_executor(source):
    """A second executor around the same weights: `sample(obs, N, prev_window=None)` on it
    means "no history", as at an episode start. A policy that keeps per-call state (BID's
    `last_decision`) gets an object of its own around the same networks."""
    from policy.runner import WindowExecutor

    return WindowExecutor(source.policy.shared_copy(), device=source.device, seed=0)
