"""What the demo says and plots about each task, in the task's own words.

One entry per task: the instruction the page opens with, the quantity the live plot shows
over a sampled window (the drum's tool height, the scoop's distance to the duck, the cosine
value), how far apart a replan's samples are (the share in the minority mode, or their spread
in centimetres), and why a run failed ("2 of 3 hits", "the duck is still in the water").
Every task-dependent branch of the demo lives here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scenes.drum_instructions import COUNTS, DEFAULT_COUNT, parse_hit_count

if TYPE_CHECKING:
    from app.instructions import InstructionCheck

#: A drum window "strikes" if the tool tip goes below this height above the head (m); the
#: hover pose between strikes is 7-10 cm above it (scripts/drum_picture.py uses the same).
STRIKE_ABOVE_HEAD = 0.04
#: Hits the drum task asks for when the instruction names no count (Table II's three).
TARGET_HITS = DEFAULT_COUNT


@dataclass(frozen=True)
class Spread:
    """How far apart one method's samples of one replan are.

    Attributes:
        text: one line for the panel, in the task's words.
        minority: share of the samples in the less common mode (0: all agree, 0.5: an even
            split), for tasks with two modes; None otherwise.
        spread_cm: root-mean-square distance of the samples' end points from their mean (cm),
            for tasks without two clear modes; None otherwise.
    """

    text: str
    minority: float | None = None
    spread_cm: float | None = None


@dataclass(frozen=True)
class TaskView:
    """The demo's description of one task.

    Attributes:
        label: the name in the Task dropdown.
        first_instruction: what the Instruction box holds when the page opens.
        plot_title, plot_axis: the live plot's title and y-axis label.
        plot_values: `(windows (N, W, A), target (3,) or None) -> (N, W)` values plotted.
        reference: (value, label) of a horizontal reference line in the plot, or None.
        spread: `(windows, target, y_now) -> Spread`.
        counts: the counts the task's policies were trained on (the instruction must name
            one of them: the drum's strikes), or None for a task without counts.
        read_count: the task's reading of the count in an instruction (raises ValueError).
        contrary: goals the task contradicts; the instruction gate refuses text nearer one
            of them than to every trained instruction.
        robot: a MuJoCo task with the arm (the cosine toy is not).
    """

    label: str
    first_instruction: str
    plot_title: str
    plot_axis: str
    plot_values: Callable[[np.ndarray, np.ndarray | None], np.ndarray]
    spread: Callable[[np.ndarray, np.ndarray | None, float | None], Spread]
    reference: tuple[float, str] | None = None
    counts: tuple[int, ...] | None = None
    read_count: Callable[[str], int] | None = None
    contrary: tuple[str, ...] = ()
    robot: bool = True

    def check(self, text: str, trained: Sequence[str], encoder) -> InstructionCheck:
        """A typed instruction checked as the panel checks it: against `trained`, with this
        task's counts, its reading of them and its contrary goals."""
        from app.instructions import check_instruction

        return check_instruction(
            text, trained, encoder,
            counts=self.counts, read_count=self.read_count, contrary=self.contrary,
        )  # fmt: skip


def _drum_heights(windows: np.ndarray, target: np.ndarray | None) -> np.ndarray:
    head_z = 0.0 if target is None else float(target[2])
    return (np.asarray(windows)[..., 2] - head_z) * 100.0


def _drum_spread(windows: np.ndarray, target, y_now=None) -> Spread:
    heights = _drum_heights(windows, target)
    strikes = int((heights.min(axis=-1) < STRIKE_ABOVE_HEAD * 100.0).sum())
    n = len(heights)
    minority = min(strikes, n - strikes) / n
    return Spread(f"{strikes} of {n} windows strike, {n - strikes} hover", minority=minority)


def _duck_distances(windows: np.ndarray, target: np.ndarray | None) -> np.ndarray:
    xyz = np.asarray(windows)[..., :3]
    if target is None:
        return np.zeros(xyz.shape[:-1])
    return np.linalg.norm(xyz - np.asarray(target)[:3], axis=-1) * 100.0


def end_point_spread_cm(windows: np.ndarray) -> float:
    """RMS distance (cm) of the windows' last positions from their mean; (N, W, >=3) in."""
    ends = np.asarray(windows)[:, -1, :3]
    return float(np.sqrt(((ends - ends.mean(axis=0)) ** 2).sum(axis=-1).mean()) * 100.0)


def _duck_spread(windows: np.ndarray, target, y_now=None) -> Spread:
    spread = end_point_spread_cm(windows)
    return Spread(f"end points {spread:.1f} cm apart (RMS)", spread_cm=spread)


def _cosine_values(windows: np.ndarray, target=None) -> np.ndarray:
    return np.asarray(windows)[..., 0]


def _cosine_spread(windows: np.ndarray, target=None, y_now: float | None = None) -> Spread:
    from scenes import cosine

    dirs = cosine.direction(np.asarray(windows), 0.0 if y_now is None else y_now)
    up = int((dirs > 0).sum())
    n = len(dirs)
    return Spread(f"{up} of {n} windows rise, {n - up} fall", minority=min(up, n - up) / n)


TASKS: dict[str, TaskView] = {
    "drum": TaskView(
        label="Drum beats",
        first_instruction="hit the drum three times",
        plot_title="Tool height, sampled windows",
        plot_axis="cm above the head",
        plot_values=_drum_heights,
        spread=_drum_spread,
        reference=(STRIKE_ABOVE_HEAD * 100.0, "strike line"),
        counts=COUNTS,
        read_count=parse_hit_count,
        contrary=(
            "stay away from the drum",
            "leave the drum alone",
            "break the drum",
            "hit the table",
        ),
    ),
    "duck": TaskView(
        label="Duck scoop",
        first_instruction="scoop the duck out of the water",
        plot_title="Ladle to duck, sampled windows",
        plot_axis="cm to the duck",
        plot_values=_duck_distances,
        spread=_duck_spread,
        contrary=(
            "drown the duck",
            "sink the duck",
            "push the duck under the water",
            "leave the duck in the water",
            "throw the duck back into the water",
            "hit the duck with the ladle",
        ),
    ),
    "cosine": TaskView(
        label="Cosine toy",
        first_instruction="",
        plot_title="y = cos(phase), sampled windows",
        plot_axis="y",
        plot_values=_cosine_values,
        spread=_cosine_spread,
        robot=False,
    ),
}
TASK_LABELS: dict[str, str] = {task: view.label for task, view in TASKS.items()}
LABEL_TASKS: dict[str, str] = {label: task for task, label in TASK_LABELS.items()}


def failure_reason(task: str, info: dict, truncated: bool) -> str:
    """Why a run ended without success, in the task's words.

    Args:
        info: the env's last info (`hits`, `duck_height`, `in_ladle`, `failure`).
        truncated: whether the time limit ended it.
    """
    failure = str(info.get("failure") or "")
    if task == "drum":
        hits = int(info.get("hits", 0))
        asked = int(info.get("target_hits", TARGET_HITS))
        if hits > asked:
            return f"{hits} hits: one more than the {asked} asked for"
        if hits < asked:
            return f"time is up at {hits} of {asked} hits"
        return f"{asked} of {asked} hits, but the stick did not come to rest"
    if task == "duck":
        if "left the tank" in failure:
            return "the duck left the tank"
        if info.get("in_ladle"):
            if float(info.get("duck_height", -1.0)) < 0.0:
                return "time is up: the duck is in the ladle but still in the water"
            return "time is up: the duck was lifted but not held up long enough"
        return "time is up: the duck is still in the water"
    if truncated:
        return "time is up"
    return failure or "the episode ended"
