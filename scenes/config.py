"""Per-task settings shared by the environments, the experts, the datasets and the policies.

`W` (the window) and `h` (the execution horizon) are named here once, with their meaning. Why
the drum uses W = 16, h = 8 is explained in docs/scenes.md ("Why the drum needs state").
"""

from __future__ import annotations

from dataclasses import dataclass

from scenes.drum_instructions import DEFAULT_COUNT
from scenes.drum_instructions import TRAINING_INSTRUCTIONS as DRUM_INSTRUCTIONS
from scenes.errors import SceneError

TASKS = ("duck", "drum")


@dataclass(frozen=True)
class TaskConfig:
    """What a task looks like to a policy and to the collector.

    Attributes:
        task: "duck" or "drum".
        window: W, the number of future actions a policy predicts at once (divisible by 4,
            because the temporal U-Net halves it twice).
        execution_horizon: h, how many actions of each window are executed before the next
            window is generated; Diff-Control conditions on the window made h steps earlier,
            which covers absolute steps [t - h, t - h + W).
        max_episode_steps: control steps before an episode is truncated ("time limit").
        control_hz: rate of the actions (10 Hz).
        physics_hz: rate of the MuJoCo step (500 Hz).
        default_episodes: how many expert demonstrations `diffcontrol collect` records
            (the paper's Table I: 50 duck, 150 drum).
        instructions: the natural-language paraphrases the demonstrations are recorded
            with. The drum's are every count's, its default count's (three strikes) first;
            an episode draws from its own count's (`scenes/drum_instructions.py`, with the
            held-out phrasings).
    """

    task: str
    window: int
    execution_horizon: int
    max_episode_steps: int
    control_hz: float
    physics_hz: float
    default_episodes: int
    instructions: tuple[str, ...]

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return round(self.physics_hz / self.control_hz)


_CONFIGS = {
    "duck": TaskConfig(
        task="duck",
        window=16,
        execution_horizon=8,
        max_episode_steps=150,
        control_hz=10.0,
        physics_hz=500.0,
        # Table I has 50; two strategies with half the episodes occluded leave about 12
        # clear-view demonstrations per strategy at 50, and a policy trained on 100 fits unseen
        # scenes three times worse than its own, so the shipped data has 300 (docs/scenes.md).
        default_episodes=300,
        instructions=(
            "scoop the duck out of the water",
            "lift the rubber duck out of the tank with the ladle",
            "use the ladle to fish the duck out of the water",
            "get the duck out of the water",
            "scoop up the floating duck",
            "pick the duck up with the ladle",
            "take the rubber duck out of the tank",
            "ladle the duck out of the water and hold it up",
            "rescue the duck from the water",
            "catch the drifting duck with the scoop",
        ),
    ),
    "drum": TaskConfig(
        task="drum",
        window=16,
        execution_horizon=8,
        max_episode_steps=120,
        control_hz=10.0,
        physics_hz=500.0,
        default_episodes=150,
        instructions=DRUM_INSTRUCTIONS[DEFAULT_COUNT]
        + tuple(t for n, texts in DRUM_INSTRUCTIONS.items() if n != DEFAULT_COUNT for t in texts),
    ),
}


def task_config(task: str) -> TaskConfig:
    """The `TaskConfig` of "duck" or "drum"; any other name raises `SceneError`."""
    if task not in _CONFIGS:
        raise SceneError(f"Unknown task {task!r}; expected one of {', '.join(TASKS)}.")
    return _CONFIGS[task]
