"""`diffcontrol eval`: evaluate a trained policy on a task.

cosine: the toy's metrics (correct_mode_rate, mode_split, rmse, rollout_rmse).
duck, drum: closed-loop rollouts in simulation (success_rate, durations, execution gaps).
With --json the last line of stdout is one JSON object {"task", "method", "metrics", ...}.
"""

from __future__ import annotations

import argparse
import json
import sys

from app.cli import CliError

TASKS = ("cosine", "duck", "drum")
METHODS = ("diff_control", "diffusion_policy", "image_bc", "modattn", "bcz_lstm")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--method", required=True, choices=METHODS)
    p.add_argument(
        "--checkpoint", help="checkpoint directory (default: the shipped one in assets/)"
    )
    p.add_argument("--trials", type=int, default=25, help="duck/drum: rollouts (default 25)")
    p.add_argument("--samples", type=int, default=20, help="cosine: windows sampled per test state")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--occlude", action="store_true", help="duck/drum: block the camera mid-episode")
    p.add_argument(
        "--instruction", help="duck/drum: instruction text (default: each episode's own)"
    )
    p.add_argument("--steps", type=int, help="denoising steps (diffusion methods)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def run(args: argparse.Namespace) -> int:
    from app.checkpoints import load_executor

    if args.task == "cosine" and (args.occlude or args.instruction):
        raise CliError("--occlude and --instruction apply to duck and drum, not cosine.")
    if args.trials < 1 or args.samples < 1:
        raise CliError("--trials and --samples should be at least 1.")
    if args.steps is not None and args.steps < 1:
        raise CliError("--steps should be at least 1.")
    from policy.train import resolve_device

    resolve_device(args.device)
    if args.instruction is not None:
        _check_instruction(args.task, args.instruction)  # before loading anything heavy
    executor = load_executor(
        args.task, args.method, device=args.device, checkpoint=args.checkpoint, seed=args.seed
    )
    executor.denoising_steps = args.steps
    if args.task == "cosine":
        from app.cosine_eval import evaluate

        metrics = evaluate(executor, num_samples=args.samples, seed=args.seed)
    else:
        from app.rollout import evaluate_task

        metrics = evaluate_task(
            executor,
            args.task,
            trials=args.trials,
            seed=args.seed,
            occlude=args.occlude,
            instruction=args.instruction,
        )
    result = {
        "task": args.task,
        "method": args.method,
        "checkpoint": str(args.checkpoint or "assets"),
        "metrics": metrics,
    }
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


def _check_instruction(task: str, text: str) -> None:
    from app.web.instructions import check_instruction
    from policy.language import get_text_encoder
    from scenes import task_config

    verdict = check_instruction(text, task_config(task).instructions, get_text_encoder())
    if not verdict.ok:
        raise CliError(verdict.message)
    print(verdict.message, file=sys.stderr)
