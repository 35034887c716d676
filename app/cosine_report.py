"""The toy cosine experiment end to end: metrics of every shipped cosine checkpoint, the
table and a figure like the paper's Fig. 2.

    python -m app.cosine_report [--out docs/cosine] [--samples 20]

Writes `<out>/table.md`, `<out>/results.json` and `<out>/cosine.png`. The numbers in the
README's cosine table are copied from `table.md`.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

PHASE = 0.35 * np.pi  # the state drawn in the figure: on the falling branch, far from a turn


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m app.cosine_report", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", default="docs/cosine", help="output folder (default docs/cosine)")
    parser.add_argument(
        "--samples", type=int, default=20, help="windows per test state (default 20)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from app.checkpoints import available_methods, load_executor
    from app.cosine_eval import evaluate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    executors = {}
    for method, reason in available_methods("cosine").items():
        if reason is not None:
            print(f"{method}: skipped ({reason})", file=sys.stderr)
            continue
        executors[method] = load_executor("cosine", method, seed=args.seed)
        print(f"{method}: evaluating ...", file=sys.stderr)
        rows[method] = evaluate(executors[method], num_samples=args.samples, seed=args.seed)
    if not rows:
        print("no cosine checkpoint in assets/checkpoints/cosine", file=sys.stderr)
        return 2
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    meta = {
        "command": "python -m app.cosine_report "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "date": time.strftime("%Y-%m-%d"),
        "commit": commit,
    }
    (out / "results.json").write_text(json.dumps({"meta": meta, "metrics": rows}, indent=2) + "\n")
    lines = [
        "| method | correct_mode_rate | mode_split | rmse | rollout_rmse |",
        "|---|---|---|---|---|",
    ]
    for method, m in rows.items():
        lines.append(
            f"| {method} | {m['correct_mode_rate']:.3f} | {m['mode_split']:.3f} | {m['rmse']:.3f} | {m['rollout_rmse']:.3f} |"
        )
    lines.append("")
    lines.append(
        f"{rows[next(iter(rows))]['num_states']} test states x {args.samples} samples; "
        f"rollouts of {rows[next(iter(rows))]['rollout_steps']} steps. `{meta['command']}` at {commit}."
    )
    (out / "table.md").write_text("\n".join(lines) + "\n")
    figure(executors, out / "cosine.png", args.samples)
    print("\n".join(lines))
    return 0


def figure(executors: dict, path: Path, samples: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.cosine_eval import rollout, sample_at
    from scenes import cosine

    colours = {"diffusion_policy": "tab:orange", "diff_control": "tab:blue"}
    names = {"diffusion_policy": "Diffusion Policy", "diff_control": "Diff-Control"}
    methods = list(executors)
    fig, axes = plt.subplots(1, len(methods) + 1, figsize=(5 * (len(methods) + 1), 3.8))
    steps = np.arange(-30, 40)
    history = cosine.previous_window(PHASE)
    h = cosine.CosineConfig().execution_horizon
    for ax, method in zip(axes, methods, strict=False):
        ax.plot(
            steps,
            cosine.curve(PHASE + cosine.PHASE_STEP * steps),
            color="0.6",
            lw=6,
            alpha=0.35,
            label="true curve",
        )
        if executors[method].policy.uses_history:
            ax.plot(
                np.arange(len(history)) - h + 1,
                history[:, 0],
                color="k",
                lw=1.5,
                ls="--",
                label="previous window (its condition)",
            )
        windows = sample_at(executors[method], PHASE, samples)
        for i, w in enumerate(windows):
            ax.plot(
                np.arange(1, len(w) + 1),
                w[:, 0],
                color=colours.get(method, "tab:green"),
                lw=1,
                alpha=0.7,
                label=f"{len(windows)} sampled windows" if i == 0 else None,
            )
        ax.plot([0], [cosine.curve(PHASE)], "ko", ms=7, label="observation y_t")
        ax.set_xlabel("step relative to the observation")
        ax.set_ylabel("y")
        ax.set_title(f"{names.get(method, method)}: windows from one observation")
        ax.legend(fontsize=7, loc="lower left")
    ax = axes[-1]
    phase0 = 0.3
    for method, ex in executors.items():
        traj, truth = rollout(ex, phase0, periods=3, seed=1)
        ax.plot(
            traj, color=colours.get(method, "tab:green"), lw=1.5, label=names.get(method, method)
        )
    ax.plot(truth, color="0.6", lw=5, alpha=0.35, label="true curve")
    ax.set_xlabel("step")
    ax.set_title("Closed-loop rollouts (3 periods)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
