"""`diffcontrol cosine-report`: the toy cosine experiment end to end.

    diffcontrol cosine-report [--out docs/cosine] [--samples 20]

Metrics of every shipped cosine checkpoint (`app.cosine_eval`), the table and a figure like
the paper's Fig. 2. Writes `<out>/table.md`, `<out>/results.json` and `<out>/cosine.png`. The
numbers in the README's cosine table are copied from `table.md`. (`python -m
app.cosine_report` is the same command.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PHASE_OVER_PI = 0.35  # the state drawn in the figure: on the falling branch, far from a turn
ROLLOUT_PHASE = 0.3  # where the figure's closed-loop rollouts start (rad)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="docs/cosine", help="output folder (default docs/cosine)")
    p.add_argument("--samples", type=int, default=20, help="windows per test state (default 20)")
    p.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    from app.checkpoints import available_methods, load_executor
    from app.cli import CliError
    from app.cosine_eval import evaluate
    from app.metadata import run_metadata

    if args.samples < 1:
        raise CliError(f"--samples should be at least 1. Got {args.samples}.")
    out = Path(args.out)
    rows, executors = {}, {}
    for method, reason in available_methods("cosine").items():
        if reason is not None:
            print(f"{method}: skipped ({reason})", file=sys.stderr)
            continue
        executors[method] = load_executor("cosine", method, seed=args.seed)
        print(f"{method}: evaluating ...", file=sys.stderr)
        rows[method] = evaluate(executors[method], num_samples=args.samples, seed=args.seed)
    if not rows:
        raise CliError("No cosine checkpoint under assets/checkpoints/cosine.")
    meta = run_metadata(" ".join(["diffcontrol cosine-report", *getattr(args, "argv", [])]))
    figure = figure_data(executors, args.samples)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(
        json.dumps({"meta": meta, "metrics": rows, "figure": figure}, indent=2) + "\n"
    )
    table = render_table(rows, meta, args.samples)
    (out / "table.md").write_text(table)
    from app.figures import cosine_figure

    cosine_figure(figure, out / "cosine.png")
    print(table, end="")
    return 0


def render_table(rows: dict, meta: dict, samples: int) -> str:
    first = rows[next(iter(rows))]
    lines = [
        "| method | correct_mode_rate | mode_split | rmse | rollout_rmse |",
        "|---|---|---|---|---|",
    ]
    for method, m in rows.items():
        lines.append(
            f"| {method} | {m['correct_mode_rate']:.3f} | {m['mode_split']:.3f} "
            f"| {m['rmse']:.3f} | {m['rollout_rmse']:.3f} |"
        )
    commit = (meta["git"].get("commit") or "unknown")[:7]
    lines += [
        "",
        f"{first['num_states']} test states x {samples} samples; rollouts of "
        f"{first['rollout_steps']} steps. `{meta['command']}` at {commit}.",
    ]
    return "\n".join(lines) + "\n"


def figure_data(executors: dict, samples: int) -> dict:
    """What `app.figures.cosine_figure` draws, as plain lists (also kept in results.json)."""
    import numpy as np

    from app.cosine_eval import rollout, sample_at
    from scenes import cosine

    phase = PHASE_OVER_PI * np.pi
    steps = np.arange(-30, 40)
    data: dict = {
        "curve": {
            "steps": steps.tolist(),
            "y": cosine.curve(phase + cosine.PHASE_STEP * steps).tolist(),
        },
        "state": float(cosine.curve(phase)),
        "horizon": cosine.CosineConfig().execution_horizon,
        "history": cosine.previous_window(phase)[:, 0].tolist(),
        "methods": {},
    }
    for method, ex in executors.items():
        windows = sample_at(ex, float(phase), samples)[:, :, 0]
        traj, truth = rollout(ex, ROLLOUT_PHASE, periods=3, seed=1)
        data["methods"][method] = {
            "windows": windows.tolist(),
            "uses_history": bool(ex.policy.uses_history),
            "rollout": traj.tolist(),
        }
        data["rollout_truth"] = truth.tolist()
    return data


def main(argv: list[str] | None = None) -> int:
    """`python -m app.cosine_report ...`: the same as `diffcontrol cosine-report ...`."""
    from app.cli import main as cli_main

    return cli_main(["cosine-report", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
