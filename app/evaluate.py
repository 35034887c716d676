"""`diffcontrol eval`: evaluate a trained policy on a task.

cosine: the toy's metrics (correct_mode_rate, mode_split, rmse, rollout_rmse).
duck, drum: closed-loop rollouts in simulation (success_rate, durations, execution gaps), each
an `app.episode.Episode` with the task's protocol (`app.catalogue.EvalProtocol`): the seeds,
`--occlude` and `--move-duck`.
--fast samples through `policy.fast`; --async replans asynchronously (the demo's closed loop)
with a simulated inference delay, given (--delay-steps) or measured; the default is
synchronous, Table II's protocol.
With --json the last line of stdout is one JSON object {"task", "method", "metrics", ...}.
"""

from __future__ import annotations

import argparse
import json
import sys

from app.cli import CliError, seed_type


def add_arguments(p: argparse.ArgumentParser) -> None:
    from app.catalogue import PROTOCOL, method_names, task_names

    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--method", required=True, choices=method_names())
    p.add_argument(
        "--checkpoint", help="checkpoint directory (default: the shipped one in assets/)"
    )
    p.add_argument(
        "--trials",
        type=int,
        default=PROTOCOL.trials,
        help=f"duck/drum: rollouts (default {PROTOCOL.trials})",
    )
    p.add_argument("--samples", type=int, default=20, help="cosine: windows sampled per test state")
    p.add_argument(
        "--seed",
        type=seed_type,
        default=0,
        help=f"episode seeds are {PROTOCOL.seed_offset} + SEED + i (default 0)",
    )
    p.add_argument(
        "--occlude",
        action="store_true",
        help=f"duck/drum: block the camera from control step {PROTOCOL.occlude_from_step} "
        "to the end",
    )
    p.add_argument(
        "--move-duck",
        action="store_true",
        help=f"duck: at control step {PROTOCOL.move_duck_at_step} move the duck "
        f"{PROTOCOL.move_duck_offset_cm[0]:g}-{PROTOCOL.move_duck_offset_cm[1]:g} cm to a "
        "random free spot (seeded per trial)",
    )
    p.add_argument(
        "--instruction",
        help="duck/drum: instruction text (default: each episode's own); on the drum its "
        "number sets the strikes asked for",
    )
    p.add_argument(
        "--count",
        type=int,
        help="drum: strikes every trial asks for, 1-5 (default 3, Table II's task); each "
        "trial's instruction is drawn from that count's paraphrases",
    )
    p.add_argument(
        "--held-out",
        action="store_true",
        help="drum: draw each trial's instruction from the phrasings no demonstration uses",
    )
    p.add_argument(
        "--no-grounding",
        action="store_true",
        help="duck/drum: give the policy the instruction's own embedding, not the training "
        "instruction it is read as (the ablation of app.instructions.grounding; training "
        "instructions are read as themselves either way)",
    )
    p.add_argument(
        "--denoising-steps",
        type=int,
        help="inference steps of the diffusion methods (default: the checkpoint's)",
    )
    p.add_argument("--steps", type=int, dest="old_steps", help=argparse.SUPPRESS)
    p.add_argument(
        "--fast",
        action="store_true",
        help="sample through the fast path (policy.fast: the same windows up to float "
        "rounding; eager where none can be built, said once)",
    )
    p.add_argument(
        "--replan-every",
        type=int,
        metavar="K",
        help="duck/drum: execute K actions of each window, then replan (1 <= K <= the "
        "checkpoint's h; default h). Diff-Control is still conditioned on the window of "
        "[t - h, t - h + W): the last h actions executed, then the rest of the newest window",
    )
    p.add_argument(
        "--no-history",
        action="store_true",
        help="duck/drum: never condition a window on the previous one, each is sampled as an "
        "episode's first (the ablation of a method's history: BC-Z LSTM's LSTM, "
        "Diff-Control's transition model, BID's coherence); for methods that read a history",
    )
    p.add_argument(
        "--async",
        dest="asynchronous",
        action="store_true",
        help="duck/drum: replan asynchronously, as the demo does: each window after the first "
        "arrives --delay-steps control steps after its request and takes over at that action, "
        "the previous window's running meanwhile (default: synchronous, Table II's protocol)",
    )
    p.add_argument(
        "--delay-steps",
        type=int,
        metavar="K",
        help="with --async: the inference delay in control steps (default: measured before "
        "the trials, ceil(median sampling time / control period))",
    )
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--video",
        metavar="DIR",
        help="duck/drum: write one MP4 per trial into DIR (the policy camera beside a view of "
        "the scene, the blocked camera and a duck move marked on a timeline)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def run(args: argparse.Namespace) -> int:
    from app.catalogue import EvalRequest, task
    from app.checkpoints import load_executor
    from policy.fast import set_inference_threads

    set_inference_threads()  # 1 thread unless DIFFCONTROL_THREADS: see docs/bench.md

    if args.old_steps is not None:
        raise CliError("--steps was renamed: use --denoising-steps N (denoising steps).")
    if args.trials < 1 or args.samples < 1:
        raise CliError("--trials and --samples should be at least 1.")
    if args.denoising_steps is not None and args.denoising_steps < 1:
        raise CliError("--denoising-steps should be at least 1.")
    info = task(args.task)
    if args.delay_steps is not None and not args.asynchronous:
        raise CliError("--delay-steps K goes with --async.")
    if args.delay_steps is not None and args.delay_steps < 0:
        raise CliError("--delay-steps should be 0 or more.")
    if args.asynchronous and not info.simulated:
        raise CliError(f"--async applies to duck and drum, not {args.task}.")
    if args.replan_every is not None and args.asynchronous:
        raise CliError("--replan-every goes with synchronous replanning; drop --async.")
    if args.replan_every is not None and not info.simulated:
        raise CliError(f"--replan-every applies to duck and drum, not {args.task}.")
    if args.no_history and not info.simulated:
        raise CliError(f"--no-history applies to duck and drum, not {args.task}.")
    if args.no_history:
        from policy.registry import method_spec

        if not method_spec(args.method).uses_history:
            raise CliError(
                f"--no-history: {args.method} reads no previous window, so there is no history "
                "to take away."
            )
    if args.asynchronous and args.video:
        raise CliError("--video records synchronous episodes; drop --async or --video.")
    request = EvalRequest(
        trials=args.trials,
        seed=args.seed,
        occlude=args.occlude,
        move_duck=args.move_duck,
        instruction=args.instruction,
        samples=args.samples,
        denoising_steps=args.denoising_steps,
        progress=not args.no_progress,
        video_dir=args.video,
        count=_strike_count(args),
        held_out=args.held_out,
        ground=not args.no_grounding,
        asynchronous=args.asynchronous,
        delay_steps=args.delay_steps,
    )
    try:
        info.check_request(info, request)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    from policy.train import resolve_device

    resolve_device(args.device)
    if args.instruction is not None:
        _check_instruction(args.task, args.instruction)  # before loading anything heavy
    executor = load_executor(
        args.task,
        args.method,
        device=args.device,
        checkpoint=args.checkpoint,
        seed=args.seed,
        fast=args.fast,
        replan_every=_replan_every(args),
        history=not args.no_history,
    )
    if args.delay_steps is not None and args.delay_steps >= executor.config.window:
        raise CliError(
            f"--delay-steps should be below the window ({executor.config.window} steps): a "
            "window that arrives after its last action has nothing left to run."
        )
    metrics = info.evaluate(info, executor, request)
    result = {
        "task": args.task,
        "method": args.method,
        "checkpoint": str(args.checkpoint or "assets"),
        "metrics": metrics,
    }
    if args.replan_every is not None:
        result["replan_every"] = executor.replan_every
    if args.no_history:
        result["history"] = "off"
    if args.fast:
        from policy.fast import sampler_backend

        result["sampler"] = sampler_backend(executor.sampler)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.method} on {args.task}:")
        for key, value in metrics.items():
            print(
                f"  {key:>20}: {value:.4f}" if isinstance(value, float) else f"  {key:>20}: {value}"
            )
    sys.stdout.flush()
    return 0


def _replan_every(args: argparse.Namespace) -> int | None:
    """--replan-every, checked against the checkpoint's h by the executor (one line)."""
    if args.replan_every is not None and args.replan_every < 1:
        raise CliError(f"--replan-every should be at least 1. Got {args.replan_every}.")
    return args.replan_every


def _strike_count(args: argparse.Namespace) -> int | None:
    """--count, or on the drum the count --instruction names (the two must agree)."""
    from scenes.drum_instructions import CountError, check_count, parse_hit_count

    try:
        count = None if args.count is None else check_count(args.count)
        if args.task != "drum" or args.instruction is None:
            return count  # check_request refuses --count off the drum
        said = parse_hit_count(args.instruction)
    except CountError as exc:
        raise CliError(str(exc)) from None
    if count is not None and count != said:
        raise CliError(
            f"--count {count} and --instruction {args.instruction!r} ({said} strikes) "
            "disagree; give one of them."
        )
    return said


def _check_instruction(task: str, text: str) -> None:
    """Refuse `text` as the demo's panel refuses it (`app.web.tasks.TaskView.check`: the
    task's trained phrasings, its counts and its contrary goals)."""
    from app.web.tasks import TASKS
    from policy.language import get_text_encoder
    from scenes import task_config

    verdict = TASKS[task].check(text, task_config(task).instructions, get_text_encoder())
    if not verdict.ok:
        raise CliError(verdict.message)
    print(verdict.message, file=sys.stderr)
