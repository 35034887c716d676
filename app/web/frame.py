"""What one tick of the simulation publishes: an immutable frame the view only draws.

The simulation thread builds a `Frame` from the state it owns (copies, read-only arrays) and
hands it to the view; nothing on the drawing side reads the environment or the session back.
A `Plan` is what the policies sampled at one replan, for the overlays and the live plot.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np


def frozen(array: np.ndarray | None, dtype=None) -> np.ndarray | None:
    """A read-only copy of `array` (None stays None)."""
    if array is None:
        return None
    out = np.array(array, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Selection:
    """How a method that picks among candidates (BID) chose its window at one replan.

    A set of windows that comes with a `Selection` holds that method's candidates ranked:
    [0] the one executed (or, for Compare, the one it would execute), [1:kept] the others it
    kept by backward coherence, [kept:] those it set aside.

    Attributes:
        kept: K, how many of the ranked windows were kept, the executed one included (all of
            them at an episode's first window, where there is no previous window to keep by).
        order: (N,) each ranked window's index among the candidates in the order drawn.
    """

    kept: int
    order: tuple[int, ...] = ()


@dataclass(frozen=True)
class Plan:
    """What the policies sampled at one replanning step.

    Attributes:
        method: the running policy.
        samples: (N, W, A) its sampled windows; samples[0] is the one executed.
        compare_method: the other policy, if `Compare` is on and it is available.
        compare_samples: (N, W, A) that policy's windows from the same observation.
        prev_window: (W, A) the window generated h steps earlier, Diff-Control's condition.
        step: control step of the episode at which it was made.
        target: (3,) the task's target at that step (the drum head, the duck), or None.
        complete: False while the extra samples are still being drawn on the sampler thread.
        delay_steps: asynchronous replanning: control steps from the request (`step`, the
            observation) to the step the executed window took over; its first `delay_steps`
            actions were not run (the previous window's ran meanwhile). 0 when synchronous.
        selection: with a method that picks among candidates (BID), how it picked: `samples`
            are then its candidates ranked (see `Selection`); None otherwise.
        compare_selection: the same for `compare_samples`.
    """

    method: str
    samples: np.ndarray
    compare_method: str | None = None
    compare_samples: np.ndarray | None = None
    prev_window: np.ndarray | None = None
    step: int = 0
    target: np.ndarray | None = None
    complete: bool = True
    delay_steps: int = 0
    selection: Selection | None = None
    compare_selection: Selection | None = None

    def with_samples(
        self,
        more: np.ndarray | None,
        compare_method: str | None,
        compare: np.ndarray | None,
        *,
        candidates: np.ndarray | None = None,
        selection: Selection | None = None,
        compare_selection: Selection | None = None,
    ) -> Plan:
        """This plan with the sampler thread's extra samples (and Compare's) added.

        `candidates` (N, W, A) with `selection`: the running policy's ranked candidates, which
        replace its samples (their [0] is the window it executed); `compare_selection` goes
        with `compare`."""
        if candidates is not None:
            samples = candidates
        else:
            samples = self.samples if more is None else np.concatenate([self.samples, more], 0)
            selection = None
        return replace(
            self,
            samples=frozen(samples),
            compare_method=compare_method if compare is not None else None,
            compare_samples=frozen(compare),
            complete=True,
            selection=selection,
            compare_selection=compare_selection if compare is not None else None,
        )


@dataclass(frozen=True)
class Frame:
    """Everything the page shows at one tick.

    Attributes:
        seq: increases by one per published frame.
        world: increases when the scene is rebuilt (a task change): the view redraws the world.
        episode: the episode's seed (a Reset changes it; the cameras aim at the new world).
        task, method: the task and the policy that runs (or will run at the next Run).
        status: idle, running, paused, success, failed: <why>, error: <what>.
        message: one line for the panel.
        hint: what the page says when the world or the browser cannot keep up (markdown).
        steps, elapsed: control steps and simulated seconds of the episode.
        hits, duck_height: the task's progress (None where it does not apply).
        target_hits: the drum's strikes asked for by the episode's instruction (None off the
            drum).
        execution_gap_cm: the last replan's gap (the paper's: the last executed action of the
            previous window against the first action of the new one), cm.
        latency_ms: the last replan's sampling time of the executed window.
        delay_steps: asynchronous replanning: control steps the last window took to arrive
            (the previous window's actions ran meanwhile); None before one arrived.
        asynchronous: the world replans without waiting for the policy.
        replans, late_windows: replans of the run, and those whose window came late:
            asynchronously, after the window being executed ran out (the arm held still);
            synchronously, after more than a control tick (the world waited for it).
        realtime_factor: simulated over wall-clock time over the last two seconds of a run.
        stream_hz: frames per second sent to the browsers now (0: paused).
        browser_hz: the slowest connected browser's measured drawing rate (None: unknown).
        occluded: whether the occluder blocks the robot camera.
        xpos, xquat: (nbody, 3), (nbody, 4) body poses of the world.
        duck_pos: (3,) the duck's position, or None.
        target: (3,) the task's target now (the drum head's centre, the duck), or None.
        workspace: (2, 3) the arm's reachable box (low, high), or None.
        image: (H, W, 3) uint8, the policy camera's frame.
        path: (T, 3) executed tool path of the episode.
        plan: the newest complete replan (kept after the run ends, until the next Run).
        running: whether a run is going or paused (Pause is live then).
        options: the panel's `Options` when the frame was made.
    """

    seq: int
    world: int
    task: str
    method: str
    status: str
    message: str
    episode: int = 0
    hint: str = ""
    steps: int = 0
    elapsed: float = 0.0
    hits: int | None = None
    target_hits: int | None = None
    duck_height: float | None = None
    execution_gap_cm: float | None = None
    latency_ms: float | None = None
    delay_steps: int | None = None
    asynchronous: bool = False
    replans: int = 0
    late_windows: int = 0
    realtime_factor: float | None = None
    stream_hz: float = 0.0
    browser_hz: float | None = None
    occluded: bool = False
    xpos: np.ndarray | None = None
    xquat: np.ndarray | None = None
    duck_pos: np.ndarray | None = None
    target: np.ndarray | None = None
    workspace: np.ndarray | None = None
    image: np.ndarray | None = None
    path: np.ndarray | None = None
    plan: Plan | None = None
    running: bool = False
    options: Any = None
