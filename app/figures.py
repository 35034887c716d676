"""Every figure the app writes, drawn with matplotlib (Agg, no display) from results dicts
(`diffcontrol reproduce`'s results.json, `diffcontrol cosine-report`'s). Method names and
colours come from `app.catalogue`.

- `execution_gap_figure`: the paper's smoothness measure per method and task, mean +- se (cm).
- `sampling_figure`: the drum's hover pose (the paper's Fig. 8): sampled windows' z over the
  window's steps, one panel per method and moment; for a method that picks among candidates
  (BID), a panel of one of its decisions beside it (candidates, kept, executed).
- `perturbation_figure`: duck success with the camera blocked (Fig. 7 right) or the duck
  moved mid-episode, beside the unperturbed success and the paper's number.
- `success_figure`: Table II's success rates beside the paper's.
- `count_figure`: the drum's counting experiment, success against the strike count asked for.
- `cosine_figure`: the toy (the paper's Fig. 2): windows sampled at one state, and closed-loop
  rollouts.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from app import catalogue  # noqa: E402

OURS_COLOUR = "#4c72b0"
PAPER_COLOUR = "#999999"
#: The strokes of a picking method's decision: (line width, alpha, colour) of the candidates
#: it set aside, of the ones it kept and of the one it executed (None: the method's colour).
DECISION_STROKES = {
    "candidates": (0.7, 0.55, "#a0a0a0"),
    "kept": (1.4, 0.9, OURS_COLOUR),
    "executed": (2.8, 1.0, None),
}


def _label(name: str) -> str:
    return catalogue.method(name).label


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
    path: str | Path,
) -> Path:
    """Grouped bars: for each method (x) and task (bar), the mean execution gap with its
    standard error, in cm.

    Args:
        gaps: task -> method -> (mean_cm, se_cm); a missing method draws no bar.
        methods: the x-axis order.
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
            ax.bar(xs[i][j], mean, w, yerr=se, capsize=3, color=catalogue.task(task).colour)
    ax.set_xticks(np.arange(len(methods)), [_label(m) for m in methods])
    ax.set_ylabel("execution gap (cm), mean ± se")
    ax.set_title("Gap between the tail of one executed window and the head of the next")
    ax.legend(
        handles=[Patch(color=catalogue.task(t).colour, label=t) for t in tasks],
        title="task",
        frameon=False,
    )
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    return _save(fig, path)


def decision_panel(ax, data: Mapping, colour: str = "#c800a0") -> dict[str, int]:
    """Draw one decision of a picking method (BID) on `ax`: the candidates it set aside thin
    and faint, the other kept ones medium, the executed one thick in `colour`
    (`DECISION_STROKES`).

    `data`: a moment's "decision" ({"candidates_z_cm": (N, W) ranked, executed first, "kept":
    K, and the strike shares over all decisions}). Returns the lines drawn per stroke."""
    ranked = np.asarray(data["candidates_z_cm"], dtype=float)
    kept = max(1, min(int(data["kept"]), len(ranked)))
    steps = np.arange(ranked.shape[1])
    drawn = {"candidates": 0, "kept": 0, "executed": 0}
    groups = (
        ("candidates", ranked[kept:], f"{len(ranked) - kept} set aside"),
        ("kept", ranked[1:kept], f"{kept - 1} other kept"),
        ("executed", ranked[:1], "executed"),
    )
    for stroke, windows, label in groups:
        lw, alpha, stroke_colour = DECISION_STROKES[stroke]
        for k, z in enumerate(windows):
            ax.plot(steps, z, color=stroke_colour or colour, lw=lw, alpha=alpha,
                    label=label if k == 0 else None)  # fmt: skip
            drawn[stroke] += 1
    return drawn


def sampling_figure(
    sampling: Mapping[str, Mapping[str, Mapping]],
    methods: Sequence[str],
    path: str | Path,
) -> Path:
    """The drum at its hover pose (Fig. 8): sampled windows' commanded z over the window.

    Args:
        sampling: method -> moment -> {"samples_z_cm": (N, W) list, "expert_z_cm": (W,) list,
            "strike_fraction": float, "strike_below_cm": float, "label": str}; z is the
            commanded tool height above the drum head in cm. Each moment is one row. A
            method whose moments have a "decision" (BID, see `app.reproduce.drum_sampling`)
            gets a second column beside its own: the first of its decisions
            (`decision_panel`) with the strike shares over all of them.
        methods: the column order (methods missing from `sampling` are left out).
    """
    methods = [m for m in methods if m in sampling]
    moments = list(next(iter(sampling.values()))) if methods else []
    columns = []
    for method in methods:
        columns.append((method, False))
        if all("decision" in sampling[method][moment] for moment in moments):
            columns.append((method, True))
    rows, cols = max(len(moments), 1), max(len(columns), 1)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.7 * cols + 0.6, 2.4 * rows + 0.6), sharex=True, sharey=True,
        squeeze=False,
    )  # fmt: skip
    for c, (method, one_decision) in enumerate(columns):
        for r, moment in enumerate(moments):
            ax = axes[r][c]
            data = sampling[method][moment]
            samples = np.asarray(data["samples_z_cm"], dtype=float)
            steps = np.arange(samples.shape[1])
            if one_decision:
                d = data["decision"]
                decision_panel(ax, d, catalogue.method(method).hex_colour)
                text = (
                    f"strike, over {d['decisions']} decisions:\n"
                    f"{round(100 * d['candidate_strike_fraction'])}% of candidates, "
                    f"{round(100 * d['kept_strike_fraction'])}% of kept"
                )
            else:
                for k, z in enumerate(samples):
                    ax.plot(steps, z, color=OURS_COLOUR, alpha=0.55, lw=1.2,
                            label="sampled windows" if k == 0 else None)  # fmt: skip
                text = f"strike in {round(100 * data['strike_fraction'])}% of samples"
            ax.plot(steps, data["expert_z_cm"], "k--", lw=1.2, label="expert")
            ax.axhline(data["strike_below_cm"], color="red", lw=0.6, ls=":")
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.text(0.03, 0.04, text, transform=ax.transAxes, fontsize=7.5)
            if one_decision and r == 0:
                d = data["decision"]
                ax.set_title(f"{_label(method)}: one decision\n"
                             f"({d['candidates']} candidates, {d['kept']} kept)",
                             fontsize=9.5)  # fmt: skip
                ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
            elif r == 0:
                title = _label(method)
                if "decision" in data:
                    title += " (executed windows)"
                ax.set_title(title, fontsize=10 if "decision" in data else None)
            if c == 0:
                ax.set_ylabel(f"{data['label']}\nz above head (cm)", fontsize=8.5)
            if r == rows - 1:
                ax.set_xlabel("step of the window")
            ax.grid(alpha=0.3)
    if methods:
        axes[0][0].legend(fontsize=7, frameon=False, loc="upper right")
    n = len(sampling[methods[0]][moments[0]]["samples_z_cm"]) if methods else 0
    pickers = [_label(m) for m, one in columns if one]
    picking = (
        f"; {', '.join(pickers)}: the window executed in each of {n} decisions, "
        "and the first decision's candidates"
        if pickers
        else ""
    )
    fig.suptitle(
        f"Drum at the hover pose: {n} sampled windows per method{picking}\n"
        "dashed: the expert's own window; red dotted: strike threshold",
        fontsize=10,
    )
    return _save(fig, path)


def perturbation_figure(
    perturbed: Mapping[str, float],
    unperturbed: Mapping[str, float],
    paper_perturbed: Mapping[str, float],
    methods: Sequence[str],
    trials: Mapping[str, int],
    title: str,
    path: str | Path,
) -> Path:
    """Duck success rates under a perturbation (the camera blocked, the duck moved): ours
    perturbed, ours without it (lighter) and the paper's number (grey, where it has one), per
    method (fractions 0..1). `title` ends "Duck scooping ..."."""
    fig, ax = plt.subplots(figsize=(1.6 * max(len(methods), 2) + 1.5, 3.6))
    xs, w = _bar_positions(len(methods), 3)
    for j, method in enumerate(methods):
        if method in perturbed:
            ax.bar(xs[0][j], 100 * perturbed[method], w, color=OURS_COLOUR)
            ax.text(xs[0][j], 100 * perturbed[method] + 1, f"{100 * perturbed[method]:.0f}",
                    ha="center", fontsize=7)  # fmt: skip
        else:
            ax.text(xs[0][j], 1, "not\ntrained", ha="center", fontsize=6.5, color="grey")
        if method in unperturbed:
            ax.bar(xs[1][j], 100 * unperturbed[method], w, color=OURS_COLOUR, alpha=0.35)
        if method in paper_perturbed:
            ax.bar(xs[2][j], 100 * paper_perturbed[method], w, color=PAPER_COLOUR)
    n = max(trials.values()) if trials else 0
    handles = [
        Patch(color=OURS_COLOUR, label=f"ours, perturbed ({n} trials)"),
        Patch(color=OURS_COLOUR, alpha=0.35, label="ours, not perturbed"),
    ]
    if paper_perturbed:
        handles.append(Patch(color=PAPER_COLOUR, label="paper, perturbed"))
    ax.legend(handles=handles, frameon=False, fontsize=8, loc="upper left")
    ax.set_xticks(np.arange(len(methods)), [_label(m) for m in methods])
    ax.set_ylim(0, 110)
    ax.set_ylabel("duck success (%)")
    ax.set_title(f"Duck scooping {title}")
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)
    return _save(fig, path)


def success_figure(
    success: Mapping[str, Mapping[str, float]],
    paper: Mapping[str, Mapping[str, float]],
    methods: Sequence[str],
    path: str | Path,
) -> Path:
    """Table II's success rates: one panel per task, ours beside the paper's (fractions).

    Args:
        success: task -> method -> our success rate (missing: not trained).
        paper: method -> task -> the paper's success rate (missing: the paper has none).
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
                ax.bar(xs[0][j], value, w, color=catalogue.task(task).colour)
                ax.text(xs[0][j], value + 1, f"{value:.0f}", ha="center", fontsize=7)
            else:
                ax.text(xs[0][j], 1, "not\ntrained", ha="center", fontsize=6.5, color="grey")
            if task in paper.get(method, {}):
                ax.bar(xs[1][j], 100 * paper[method][task], w, color=PAPER_COLOUR)
        ax.set_xticks(np.arange(len(methods)), [_label(m) for m in methods], fontsize=7.5)
        ax.set_title(f"{task}: ours (colour) vs paper (grey)")
        ax.set_ylim(0, 110)
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
    axes[0][0].set_ylabel("success (%)")
    return _save(fig, path)


def cosine_figure(data: Mapping, path: str | Path) -> Path:
    """The cosine toy (Fig. 2): per method, the windows sampled at one state (with the
    previous window that conditions a method with history), and closed-loop rollouts.

    Args:
        data: {"curve": {"steps", "y"} the true curve around the state, "state": y_t,
            "horizon": h, "history": (W,) the previous window, "methods": method ->
            {"windows": (N, W), "uses_history": bool, "rollout": (T,)},
            "rollout_truth": (T,)}.
    """
    methods = list(data["methods"])
    fig, axes = plt.subplots(1, len(methods) + 1, figsize=(5 * (len(methods) + 1), 3.8))
    steps = np.asarray(data["curve"]["steps"])
    history = np.asarray(data["history"])
    h = data["horizon"]
    for ax, name in zip(axes, methods, strict=False):
        m = data["methods"][name]
        colour = catalogue.method(name).hex_colour
        ax.plot(steps, data["curve"]["y"], color="0.6", lw=6, alpha=0.35, label="true curve")
        if m["uses_history"]:
            ax.plot(np.arange(len(history)) - h + 1, history, color="k", lw=1.5, ls="--",
                    label="previous window (its condition)")  # fmt: skip
        windows = np.asarray(m["windows"])
        for i, w in enumerate(windows):
            ax.plot(np.arange(1, len(w) + 1), w, color=colour, lw=1, alpha=0.7,
                    label=f"{len(windows)} sampled windows" if i == 0 else None)  # fmt: skip
        ax.plot([0], [data["state"]], "ko", ms=7, label="observation y_t")
        ax.set_xlabel("step relative to the observation")
        ax.set_ylabel("y")
        ax.set_title(f"{_label(name)}: windows from one observation")
        ax.legend(fontsize=7, loc="lower left")
    ax = axes[-1]
    for name in methods:
        ax.plot(data["methods"][name]["rollout"], color=catalogue.method(name).hex_colour,
                lw=1.5, label=_label(name))  # fmt: skip
    ax.plot(data["rollout_truth"], color="0.6", lw=5, alpha=0.35, label="true curve")
    ax.set_xlabel("step")
    ax.set_title("Closed-loop rollouts (3 periods)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return _save(fig, path)


def count_figure(
    data: Mapping[str, Mapping[str, Mapping[int, float]]],
    methods: Sequence[str],
    trials: Mapping[str, int],
    path: str | Path,
) -> Path:
    """The drum's counting experiment: success against the strike count N asked for, one
    line per method (training phrasings solid, held-out phrasings dashed).

    Args:
        data: method -> {"trained": {N: rate}, "held_out": {N: rate}} (`app.counting`).
        methods: the methods to draw, in order.
        trials: {"trained": trials per point, "held_out": ...} for the caption.
    """
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for m in methods:
        colour = catalogue.method(m).hex_colour
        for kind, style, label in (("trained", "-", _label(m)), ("held_out", "--", None)):
            points = sorted(data[m].get(kind, {}).items())
            if points:
                n, rate = zip(*points, strict=True)
                ax.plot(n, 100 * np.asarray(rate), style, marker="o", markersize=4,
                        color=colour, label=label)  # fmt: skip
    for style, label in (("-", "training phrasings"), ("--", "held-out phrasings")):
        ax.plot([], [], style, color="#555555", label=label)
    ax.set_xlabel("strikes asked for (N)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-3, 103)
    ax.set_xticks(range(1, 6))
    ax.set_title(
        f"Drum: exactly N strikes, then rest ({trials.get('trained', '?')} trials per point; "
        f"dashed: held-out phrasings, {trials.get('held_out', '?')})",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    return _save(fig, path)
