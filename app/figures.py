"""The evaluation's figures, drawn with matplotlib (Agg, no display) from the results dicts
that `app.reproduce` writes to results.json.

- `execution_gap_figure`: the paper's smoothness measure per method and task, mean +- se (cm).
- `sampling_figure`: the drum's hover pose (the paper's Fig. 8): sampled windows' z over the
  window's steps, one panel per method and moment.
- `occlusion_figure`: duck success with the camera blocked mid-episode (Fig. 7 right), beside
  the unoccluded success and the paper's occluded numbers.
- `success_figure`: Table II's success rates beside the paper's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

# One colour per task and a fixed method order, shared by every figure.
TASK_COLOURS = {"duck": "#e0a100", "drum": "#4c72b0"}
OURS_COLOUR = "#4c72b0"
PAPER_COLOUR = "#999999"


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _bar_positions(n_groups: int, n_bars: int, width: float = 0.8):
    """(n_bars, n_groups) x positions of grouped bars and the width of one bar."""
    w = width / n_bars
    x = np.arange(n_groups)
    return [x - width / 2 + w * (i + 0.5) for i in range(n_bars)], w


def execution_gap_figure(
    gaps: Mapping[str, Mapping[str, tuple[float, float]]],
    methods: Sequence[str],
    names: Mapping[str, str],
    path: str | Path,
) -> Path:
    """Grouped bars: for each method (x) and task (bar), the mean execution gap with its
    standard error, in cm.

    Args:
        gaps: task -> method -> (mean_cm, se_cm); a missing method draws no bar.
        methods: the x-axis order.
        names: method -> display name.
    """
    tasks = list(gaps)
    fig, ax = plt.subplots(figsize=(1.6 * max(len(methods), 2) + 1.5, 3.6))
    xs, w = _bar_positions(len(methods), max(len(tasks), 1))
    for i, task in enumerate(tasks):
        for j, method in enumerate(methods):
            if method not in gaps[task]:
                ax.text(xs[i][j], 0, "not\ntrained", ha="center", fontsize=6.5, color="grey")
                continue
            mean, se = gaps[task][method]
            ax.bar(xs[i][j], mean, w, yerr=se, capsize=3, color=TASK_COLOURS.get(task))
    ax.set_xticks(np.arange(len(methods)), [names.get(m, m) for m in methods])
    ax.set_ylabel("execution gap (cm), mean ± se")
    ax.set_title("Gap between the tail of one executed window and the head of the next")
    ax.legend(
        handles=[Patch(color=TASK_COLOURS.get(t), label=t) for t in tasks],
        title="task",
        frameon=False,
    )
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    return _save(fig, path)


def sampling_figure(
    sampling: Mapping[str, Mapping[str, Mapping]],
    methods: Sequence[str],
    names: Mapping[str, str],
    path: str | Path,
) -> Path:
    """The drum at its hover pose (Fig. 8): sampled windows' commanded z over the window.

    Args:
        sampling: method -> moment -> {"samples_z_cm": (N, W) list, "expert_z_cm": (W,) list,
            "strike_fraction": float, "strike_below_cm": float, "label": str}; z is the
            commanded tool height above the drum head in cm. Each moment is one row.
        methods: the column order (methods missing from `sampling` are left out).
    """
    methods = [m for m in methods if m in sampling]
    moments = list(next(iter(sampling.values()))) if methods else []
    rows, cols = max(len(moments), 1), max(len(methods), 1)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.7 * cols + 0.6, 2.4 * rows + 0.6), sharex=True, sharey=True,
        squeeze=False,
    )  # fmt: skip
    for c, method in enumerate(methods):
        for r, moment in enumerate(moments):
            ax = axes[r][c]
            data = sampling[method][moment]
            samples = np.asarray(data["samples_z_cm"], dtype=float)
            steps = np.arange(samples.shape[1])
            for k, z in enumerate(samples):
                ax.plot(steps, z, color=OURS_COLOUR, alpha=0.55, lw=1.2,
                        label="sampled windows" if k == 0 else None)  # fmt: skip
            ax.plot(steps, data["expert_z_cm"], "k--", lw=1.2, label="expert")
            ax.axhline(data["strike_below_cm"], color="red", lw=0.6, ls=":")
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.text(
                0.03, 0.04, f"strike in {round(100 * data['strike_fraction'])}% of samples",
                transform=ax.transAxes, fontsize=7.5,
            )  # fmt: skip
            if r == 0:
                ax.set_title(names.get(method, method))
            if c == 0:
                ax.set_ylabel(f"{data['label']}\nz above head (cm)", fontsize=8.5)
            if r == rows - 1:
                ax.set_xlabel("step of the window")
            ax.grid(alpha=0.3)
    if methods:
        axes[0][0].legend(fontsize=7, frameon=False, loc="upper right")
    n = len(sampling[methods[0]][moments[0]]["samples_z_cm"]) if methods else 0
    fig.suptitle(
        f"Drum at the hover pose: {n} sampled windows per method\n"
        "dashed: the expert's own window; red dotted: strike threshold",
        fontsize=10,
    )
    return _save(fig, path)


def occlusion_figure(
    occluded: Mapping[str, float],
    unoccluded: Mapping[str, float],
    paper_occluded: Mapping[str, float],
    methods: Sequence[str],
    names: Mapping[str, str],
    trials: Mapping[str, int],
    path: str | Path,
) -> Path:
    """Duck success rates with the camera blocked mid-episode: ours occluded, ours without
    occlusion (lighter) and the paper's occluded number (grey), per method (fractions 0..1)."""
    fig, ax = plt.subplots(figsize=(1.6 * max(len(methods), 2) + 1.5, 3.6))
    xs, w = _bar_positions(len(methods), 3)
    for j, method in enumerate(methods):
        if method in occluded:
            ax.bar(xs[0][j], 100 * occluded[method], w, color=OURS_COLOUR)
            ax.text(xs[0][j], 100 * occluded[method] + 1, f"{100 * occluded[method]:.0f}",
                    ha="center", fontsize=7)  # fmt: skip
        else:
            ax.text(xs[0][j], 1, "not\ntrained", ha="center", fontsize=6.5, color="grey")
        if method in unoccluded:
            ax.bar(xs[1][j], 100 * unoccluded[method], w, color=OURS_COLOUR, alpha=0.35)
        ax.bar(xs[2][j], 100 * paper_occluded[method], w, color=PAPER_COLOUR)
    n = max(trials.values()) if trials else 0
    ax.legend(
        handles=[
            Patch(color=OURS_COLOUR, label=f"ours, occluded ({n} trials)"),
            Patch(color=OURS_COLOUR, alpha=0.35, label="ours, not occluded"),
            Patch(color=PAPER_COLOUR, label="paper, occluded"),
        ],
        frameon=False,
        fontsize=8,
        loc="upper left",
    )
    ax.set_xticks(np.arange(len(methods)), [names.get(m, m) for m in methods])
    ax.set_ylim(0, 110)
    ax.set_ylabel("duck success (%)")
    ax.set_title("Duck scooping with the camera blocked mid-episode")
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    return _save(fig, path)


def success_figure(
    success: Mapping[str, Mapping[str, float]],
    paper: Mapping[str, Mapping[str, float]],
    methods: Sequence[str],
    names: Mapping[str, str],
    path: str | Path,
) -> Path:
    """Table II's success rates: one panel per task, ours beside the paper's (fractions).

    Args:
        success: task -> method -> our success rate (missing: not trained).
        paper: method -> task -> the paper's success rate.
    """
    tasks = list(success)
    fig, axes = plt.subplots(
        1, len(tasks), figsize=(4.2 * len(tasks), 3.4), sharey=True, squeeze=False
    )
    xs, w = _bar_positions(len(methods), 2)
    for ax, task in zip(axes[0], tasks, strict=True):
        for j, method in enumerate(methods):
            if method in success[task]:
                value = 100 * success[task][method]
                ax.bar(xs[0][j], value, w, color=TASK_COLOURS.get(task, OURS_COLOUR))
                ax.text(xs[0][j], value + 1, f"{value:.0f}", ha="center", fontsize=7)
            else:
                ax.text(xs[0][j], 1, "not\ntrained", ha="center", fontsize=6.5, color="grey")
            ax.bar(xs[1][j], 100 * paper[method][task], w, color=PAPER_COLOUR)
        ax.set_xticks(np.arange(len(methods)), [names.get(m, m) for m in methods], fontsize=7.5)
        ax.set_title(f"{task}: ours (colour) vs paper (grey)")
        ax.set_ylim(0, 110)
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
    axes[0][0].set_ylabel("success (%)")
    return _save(fig, path)
