"""Measure "Occlude camera" in the demo: N runs of the demo's own session (no browser), the
camera blocked at control step 20 of each, how many still end in success.

    python scripts/measure_occlusion_demo.py [--method diff_control] [--runs 10]
        [--first-seed 10000] [--occlude-at 20] [--samples 8] [--no-compare] [--json]
        [--task duck|drum] [--instruction TEXT]

The same for a typed instruction on the drum, the camera left alone ("hit the drum twice"
should end in "2 of 2"):

    python scripts/measure_occlusion_demo.py --task drum --occlude-at -1 \
        --instruction "hit the drum twice"

Each run does what a person at the page does: the episode is chosen (Reset to seed
first_seed + i: evaluation seeds, never a demonstration's scene), Run starts the shipped
checkpoint with the instruction the page opens with, and "Occlude camera" is ticked once the
run has executed `--occlude-at` control steps (the evaluation's `--occlude` protocol starts
there too). The session is built as `diffcontrol demo` builds it: the fast sampling path,
the asynchronous world (the arm keeps moving while the next window is sampled), and the
page's default sampling settings (8 samples drawn per replan, Compare on); so the result
depends on the machine's load, which is printed. The figure in docs/app.md comes from here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: Longest wall time one run may take (150 control steps are 15 s at real time).
RUN_TIMEOUT_S = 240.0
POLL_S = 0.005


class MeasureError(Exception):
    """A bad argument or a run that could not be made, in one line."""


class StepGate:
    """Holds the simulation thread for a moment after the env's `at`-th step since its last
    reset, until the script has queued its "Occlude camera" command, so that the command
    runs before the next control step (polling the published frames from another thread
    under load ticked it one or two steps late). Used through `Session(make_env=...)`; the
    occlusion itself goes through the demo's own `request_occluded`, as the checkbox does."""

    def __init__(self, make_env) -> None:
        self._make_env = make_env
        self.at: int | None = None
        self.reached = threading.Event()
        self.queued = threading.Event()

    def arm(self, at: int | None) -> None:
        self.at = at
        self.reached.clear()
        self.queued.clear()

    def make_env(self, task: str):
        import gymnasium

        gate = self

        class Gated(gymnasium.Wrapper):
            steps = 0

            def reset(self, **kwargs):
                self.steps = 0
                return self.env.reset(**kwargs)

            def step(self, action):
                out = self.env.step(action)
                self.steps += 1
                if gate.at is not None and self.steps == gate.at and not gate.reached.is_set():
                    gate.reached.set()
                    gate.queued.wait(10.0)
                return out

        return Gated(self._make_env(task))


def wait_for_step(session, step: int, timeout: float) -> int:
    """Poll the session's published frames until its run has executed `step` control steps
    (or ended); returns the steps then."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        frame = session.frame
        if frame.steps >= step or frame.status not in ("running", "paused"):
            return frame.steps
        time.sleep(POLL_S)
    raise MeasureError(f"The run did not reach control step {step} within {timeout:.0f} s.")


def wait_for_end(session, timeout: float):
    """(the run's last frame, the replans whose Compare windows were drawn), polling the
    published frames until the run ends."""
    deadline = time.monotonic() + timeout
    compared: set[int] = set()
    while time.monotonic() < deadline:
        frame = session.frame
        plan = frame.plan
        if plan is not None and plan.compare_samples is not None:
            compared.add(plan.step)
        if frame.status not in ("running", "paused"):
            return frame, len(compared)
        time.sleep(0.05)
    raise MeasureError(f"A run did not end within {timeout:.0f} s.")


def one_run(
    session, gate: StepGate, method: str, instruction: str, seed: int, occlude_at: int | None
) -> dict:
    """Reset to `seed`, Run `method`, tick "Occlude camera" after `occlude_at` control steps
    (None: never); returns what happened."""
    gate.arm(None)
    session.request_reset(seed).result(60)
    gate.arm(occlude_at)
    session.request_run(method, instruction, None).result(120)
    # A frame published after the Run (the panel reads the same): the run is going.
    frame = session.sync(60)
    if frame.status not in ("running", "paused"):
        raise MeasureError(f"Seed {seed}: the run did not start ({frame.status}: {frame.message}).")
    start = time.monotonic()
    occluded_at = None
    if occlude_at is not None:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while not gate.reached.wait(0.1):
            if session.frame.status not in ("running", "paused"):
                break  # ended before that step: nothing to occlude
            if time.monotonic() > deadline:
                raise MeasureError(f"Seed {seed}: step {occlude_at} was not reached in time.")
        if gate.reached.is_set():
            future = session.request_occluded(True)
            # Queued behind it before the world goes on, so both run in the same pass of
            # the simulation thread: the step at which the board went up.
            readback = session.submit(lambda: session.steps)
            gate.queued.set()
            future.result(30)
            occluded_at = readback.result(30)
    frame, compared = wait_for_end(session, RUN_TIMEOUT_S)
    if not (frame.status == "success" or frame.status.startswith("failed")):
        raise MeasureError(f"Seed {seed}: the run ended as {frame.status!r}: {frame.message}")
    return {
        "seed": seed,
        "success": frame.status == "success",
        "status": frame.status,
        "steps": frame.steps,
        "occluded_at_step": occluded_at,
        "occluded_at_end": bool(frame.occluded),
        "hits": getattr(frame, "hits", None),
        "target_hits": getattr(frame, "target_hits", None),
        "replans": frame.replans,
        "late_windows": frame.late_windows,
        # replans whose Compare windows reached the page (0 with Compare on: it failed)
        "compare_drawn": compared,
        "wall_s": round(time.monotonic() - start, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("--method", default="diff_control")
    parser.add_argument("--task", default="duck", choices=("duck", "drum"))
    parser.add_argument(
        "--instruction", help="what is typed (default: the instruction the page opens with)"
    )
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=10_000)
    parser.add_argument("--occlude-at", type=int, default=20, help="control step (-1: never)")
    parser.add_argument("--samples", type=int, default=8, help="windows drawn per replan (page: 8)")
    parser.add_argument("--no-compare", action="store_true", help="Compare off (page: on)")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args(argv)
    try:
        if args.runs < 1:
            raise MeasureError("--runs should be at least 1.")
        if args.first_seed < 0:
            raise MeasureError("--first-seed should be a non-negative episode seed.")
        if args.occlude_at < -1:
            raise MeasureError("--occlude-at should be a control step, or -1 for never.")
        result = measure(args)
    except MeasureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    return 0


def measure(args) -> dict:
    from app.checkpoints import load_executor
    from app.web.policies import METHOD_LABELS, PolicyBook
    from app.web.session import Session
    from app.web.tasks import TASKS
    from policy.fast import set_inference_threads

    if args.method not in METHOD_LABELS or args.method == "expert":
        names = ", ".join(m for m in METHOD_LABELS if m != "expert")
        raise MeasureError(f"--method should be one of {names}; got {args.method!r}.")
    set_inference_threads()  # as `diffcontrol demo`
    load_before = os.getloadavg()
    from app.web.session import default_make_env

    gate = StepGate(default_make_env)
    task = args.task
    instruction = args.instruction or TASKS[task].first_instruction
    if args.instruction is not None:  # refused as the panel refuses it
        from app import catalogue
        from policy.language import get_text_encoder

        trained = tuple(catalogue.task(task).instructions)  # what the panel checks against
        check = TASKS[task].check(instruction, trained, get_text_encoder())
        if not check.ok:
            raise MeasureError(check.message)
    session = Session(
        task,
        policies=PolicyBook(loader=partial(load_executor, fast=True)),
        make_env=gate.make_env,
    )
    session.start()
    try:
        why = session.policies.available(task).get(args.method)
        if why is not None:
            raise MeasureError(f"{METHOD_LABELS[args.method]} cannot run on the {task}: {why}.")
        try:
            session.set_options(num_samples=args.samples, compare=not args.no_compare)
        except ValueError as exc:
            raise MeasureError(str(exc)) from None
        occlude_at = None if args.occlude_at < 0 else args.occlude_at
        runs = []
        for i in range(args.runs):
            row = one_run(session, gate, args.method, instruction, args.first_seed + i, occlude_at)
            runs.append(row)
            hits = "" if row["hits"] is None else f"{row['hits']} of {row['target_hits']} hits; "
            print(
                f"seed {row['seed']}: {row['status']} after {row['steps']} steps; {hits}occluded at step "
                f"{row['occluded_at_step']}, {row['late_windows']} of {row['replans']} windows late, "
                f"Compare drawn at {row['compare_drawn']} of them, {row['wall_s']} s",
                flush=True,
            )
    finally:
        session.stop()
    wins = sum(r["success"] for r in runs)
    when = (
        "camera never occluded"
        if args.occlude_at < 0
        else f"camera occluded at step {args.occlude_at}"
    )
    load_after = os.getloadavg()
    print(
        f"{METHOD_LABELS[args.method]} on the {task}, {instruction!r}, {when}: {wins} of "
        f"{len(runs)} runs succeeded (seeds {args.first_seed}-{args.first_seed + len(runs) - 1}, "
        f"samples {args.samples}, compare {'off' if args.no_compare else 'on'}; "
        f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after, {os.cpu_count()} CPUs)"
    )
    return {
        "method": args.method,
        "task": task,
        "instruction": instruction,
        "occlude_at": args.occlude_at,
        "runs": runs,
        "successes": wins,
        "samples": args.samples,
        "compare": not args.no_compare,
        "load_before": load_before[0],
        "load_after": load_after[0],
        "cpus": os.cpu_count(),
    }


if __name__ == "__main__":
    sys.exit(main())
