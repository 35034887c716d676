"""The catalogue: every method and task the app knows, with what the app shows of them.

Every CLI choice, table, legend, panel list and figure reads this module; nothing else in
`app/` lists methods or tasks. The policy-level facts of a method (its class, options class,
whether it reads history, samples stochastically or needs an image) live in
`policy/registry.py` and are reached through `MethodInfo.spec`; this module adds the
presentation facts keyed by the same names (`policy.config.METHODS`). Importing it loads no
torch and no MuJoCo, so `diffcontrol --help` stays quick.

    from app.catalogue import METHODS, TASKS, method, task
    method("diff_control").label          # "Diff-Control"
    task("duck").make_env(image_size=96)  # a gymnasium env
    task("duck").protocol.seeds(0, 25)    # [10000, ..., 10024]
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from policy.config import METHODS as POLICY_METHODS

# ---- methods ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class MethodInfo:
    """A method as the app presents it.

    Attributes:
        name: the method's name (CLI, checkpoints, results, GUI).
        label: its name in tables, legends and the panel.
        colour: (R, G, B) of its lines and bars.
        colour_name: the colour's name, as the panel's legend says it.
        paper: the paper's real-robot success rates (Table II, Fig. 7 right), fractions:
            "duck", "drum", "duck_occluded"; None where the paper has no number.
    """

    name: str
    label: str
    colour: tuple[int, int, int]
    colour_name: str
    paper: dict[str, float] = field(default_factory=dict)

    @property
    def spec(self):
        """The policy-level facts: `policy.registry.MethodSpec` (imports torch)."""
        from policy.registry import method_spec

        return method_spec(self.name)

    @property
    def hex_colour(self) -> str:
        return "#{:02x}{:02x}{:02x}".format(*self.colour)


_METHODS = (
    # Table II's row order (the paper's): the baselines, then the two diffusion methods.
    MethodInfo(
        "image_bc",
        "Image-BC",
        (0, 140, 40),
        "green",
        {"duck": 0.16, "drum": 0.00, "duck_occluded": 0.00},
    ),
    MethodInfo(
        "modattn",
        "ModAttn",
        (120, 20, 170),
        "purple",
        {"duck": 0.12, "drum": 0.00, "duck_occluded": 0.00},
    ),
    MethodInfo(
        "bcz_lstm",
        "BC-Z LSTM",
        (0, 130, 130),
        "teal",
        {"duck": 0.36, "drum": 0.00, "duck_occluded": 0.10},
    ),
    MethodInfo(
        "diffusion_policy",
        "Diffusion Policy",
        (235, 75, 0),
        "orange",
        {"duck": 0.76, "drum": 0.24, "duck_occluded": 0.50},
    ),
    MethodInfo(
        "diff_control",
        "Diff-Control",
        (0, 50, 220),
        "blue",
        {"duck": 0.84, "drum": 0.72, "duck_occluded": 0.80},
    ),
    # Not in the paper (Liu et al., ICLR 2025): a training-free decoder of Diffusion Policy.
    MethodInfo("bid", "BID", (200, 0, 160), "magenta"),
)
#: name -> MethodInfo, in Table II's order.
METHODS: dict[str, MethodInfo] = {m.name: m for m in _METHODS}
assert set(METHODS) == set(POLICY_METHODS), "app/catalogue.py and policy.config.METHODS differ"
#: The scripted expert, which the demo and the scripts can run like a method.
EXPERT = MethodInfo("expert", "Expert", (90, 90, 90), "grey")


def method(name: str) -> MethodInfo:
    if name == EXPERT.name:
        return EXPERT
    if name not in METHODS:
        raise KeyError(f"Unknown method {name!r}; expected one of {', '.join(METHODS)}.")
    return METHODS[name]


def method_names() -> tuple[str, ...]:
    """The methods in Table II's order."""
    return tuple(METHODS)


# ---- the evaluation protocol -----------------------------------------------------------------


@dataclass(frozen=True)
class EvalProtocol:
    """How a robot task is evaluated; fixed before any rollout, never tuned to a result.

    Attributes:
        trials: rollouts per (task, method) (the paper's 25).
        seed_offset: evaluation episode seeds are seed_offset + seed + i, so that they never
            coincide with the seeds the demonstrations were collected with (0 .. episodes - 1).
        occlude_from_step: `--occlude` blocks the camera from this control step to the end
            (2 s in, once the arm is on its way and before it reaches the duck; Fig. 7 right).
        move_duck_at_step: `--move-duck` moves the duck at this control step ...
        move_duck_offset_cm: ... by a random horizontal offset in this range (low, high) to
            a free spot of the tank, drawn from each trial's seed.
    """

    trials: int = 25
    seed_offset: int = 10_000
    occlude_from_step: int = 20
    move_duck_at_step: int = 20
    move_duck_offset_cm: tuple[float, float] = (8.0, 12.0)

    def seeds(self, seed: int, trials: int) -> list[int]:
        return [self.seed_offset + seed + i for i in range(trials)]

    def perturbations(self, occlude: bool = False, move_duck: bool = False) -> tuple:
        """The `app.episode` schedule of an evaluation with these switches."""
        from app.episode import MoveDuck, Occlude

        out: list = []
        if occlude:
            out.append(Occlude(start=self.occlude_from_step))
        if move_duck:
            out.append(MoveDuck(at=self.move_duck_at_step, offset_cm=self.move_duck_offset_cm))
        return tuple(out)


PROTOCOL = EvalProtocol()


@dataclass(frozen=True)
class EvalRequest:
    """One `diffcontrol eval` of a task (what the command line asked for).

    Attributes:
        trials: rollouts (robot tasks).
        seed: evaluation seed offset (episode seeds: protocol.seed_offset + seed + i).
        occlude: camera blocked from the protocol's step on (robot tasks with a camera).
        move_duck: the duck moved at the protocol's step (the duck only).
        instruction: instruction text for every episode (default: each episode's own).
        samples: windows sampled per test state (the cosine toy).
        denoising_steps: inference steps of the diffusion methods (None: the checkpoint's).
        progress: show a progress bar.
        video_dir: write one MP4 per trial into this folder (`app.video`; robot tasks).
        count: drum: the strikes every trial asks for (1-5; None: the env's default, 3),
            each trial's instruction drawn from that count's paraphrases unless `instruction`
            is given (whose count it must be: `app.evaluate` reads it from the text).
        held_out: drum: draw each trial's instruction from the phrasings no demonstration
            uses (`scenes.drum_instructions.HELD_OUT_INSTRUCTIONS`).
        ground: give the policy the training instruction each trial's instruction is read as
            (`app.instructions.grounding`); False: the instruction's own embedding (the
            ablation). Training instructions are read as themselves either way.
        asynchronous: robot tasks: replan asynchronously (`app.episode`): every window after
            the first arrives `delay_steps` control steps after its request and takes over at
            its action `delay_steps`, the previous window's actions running meanwhile.
        delay_steps: the simulated inference delay of `asynchronous`, in control steps; None:
            measured before the trials (ceil of the median sampling time over the control
            period).
    """

    trials: int = 25
    seed: int = 0
    occlude: bool = False
    move_duck: bool = False
    instruction: str | None = None
    samples: int = 20
    denoising_steps: int | None = None
    progress: bool = True
    video_dir: str | None = None
    count: int | None = None
    held_out: bool = False
    ground: bool = True
    asynchronous: bool = False
    delay_steps: int | None = None


# ---- tasks -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskInfo:
    """A task as the app runs and presents it.

    Attributes:
        name: "duck", "drum" or "cosine".
        label: its name in the panel and in figures.
        colour: its bars' colour in figures (hex).
        simulated: it has a MuJoCo env, an expert and closed-loop rollouts (the cosine toy
            has neither; its evaluation samples windows at test states).
        movable_duck: `MoveDuck` / `--move-duck` apply.
        in_table: it is a column of Table II (`diffcontrol reproduce`).
        experiments: what `diffcontrol reproduce` runs on it: "eval" (Table II), "occlusion"
            (`--occlude`), "move_duck" (`--move-duck`), "sampling" (the drum's Fig. 8),
            "counts" (the drum's strike counts 1-5, `app.counting`).
        dataset: `dataset(task, method, data, episodes, seed, episode_range=) -> (PolicyConfig,
            WindowDataset)`, the training windows (`app.datasets`).
        evaluate: `evaluate(task_info, executor, EvalRequest) -> metrics dict`.
        check_request: raises `ValueError` with a sentence if the request does not apply.
    """

    name: str
    label: str
    colour: str
    simulated: bool
    movable_duck: bool
    in_table: bool
    dataset: Callable[..., tuple]
    evaluate: Callable[[TaskInfo, Any, EvalRequest], dict]
    check_request: Callable[[TaskInfo, EvalRequest], None]
    experiments: tuple[str, ...] = ()
    protocol: EvalProtocol = PROTOCOL

    @property
    def instructions(self) -> tuple[str, ...]:
        """The task's instruction paraphrases (none for the cosine toy)."""
        if not self.simulated:
            return ()
        from scenes import task_config

        return task_config(self.name).instructions

    def make_env(self, **options):
        """`scenes.make(name, **options)`: image_size, camera, render_mode."""
        if not self.simulated:
            raise ValueError(f"The {self.label} has no simulated scene.")
        import scenes

        return scenes.make(self.name, **options)

    def expert(self, env):
        """The scripted expert for an env of this task."""
        import scenes

        return scenes.expert(env)


def _robot_dataset(*args, **kwargs) -> tuple:
    from app.datasets import robot_dataset

    return robot_dataset(*args, **kwargs)


def _cosine_dataset(*args, **kwargs) -> tuple:
    from app.datasets import cosine_dataset

    return cosine_dataset(*args, **kwargs)


def _check_robot(info: TaskInfo, req: EvalRequest) -> None:
    if req.move_duck and not info.movable_duck:
        raise ValueError(f"--move-duck applies to the duck task, not {info.name}.")
    if req.count is not None and info.name != "drum":
        raise ValueError(f"--count (strikes) applies to the drum task, not {info.name}.")
    if req.held_out and info.name != "drum":
        raise ValueError(f"--held-out (phrasings) applies to the drum task, not {info.name}.")
    if req.held_out and req.instruction is not None:
        raise ValueError("--held-out draws each trial's instruction; it excludes --instruction.")


def _evaluate_robot(info: TaskInfo, executor, req: EvalRequest) -> dict:
    from app.rollout import evaluate_task

    return evaluate_task(executor, info.name, req)


def _check_cosine(info: TaskInfo, req: EvalRequest) -> None:
    if req.occlude or req.move_duck or req.instruction or req.video_dir or req.count:
        raise ValueError(
            "--occlude, --move-duck, --instruction, --count and --video apply to duck and drum, "
            "not cosine."
        )
    if req.held_out:
        raise ValueError("--held-out applies to the drum, not cosine.")
    if not req.ground:
        raise ValueError("--no-grounding applies to duck and drum (cosine reads no text).")


def _evaluate_cosine(info: TaskInfo, executor, req: EvalRequest) -> dict:
    from app.cosine_eval import evaluate

    return evaluate(
        executor, num_samples=req.samples, seed=req.seed, denoising_steps=req.denoising_steps
    )


_TASKS = (
    TaskInfo(
        name="duck",
        label="Duck scoop",
        colour="#e0a100",
        simulated=True,
        movable_duck=True,
        in_table=True,
        dataset=_robot_dataset,
        evaluate=_evaluate_robot,
        check_request=_check_robot,
        experiments=("eval", "occlusion", "move_duck"),
    ),
    TaskInfo(
        name="drum",
        label="Drum beats",
        colour="#4c72b0",
        simulated=True,
        movable_duck=False,
        in_table=True,
        dataset=_robot_dataset,
        evaluate=_evaluate_robot,
        check_request=_check_robot,
        experiments=("eval", "sampling", "counts"),
    ),
    TaskInfo(
        name="cosine",
        label="Cosine toy",
        colour="#888888",
        simulated=False,
        movable_duck=False,
        in_table=False,
        dataset=_cosine_dataset,
        evaluate=_evaluate_cosine,
        check_request=_check_cosine,
    ),
)
#: name -> TaskInfo
TASKS: dict[str, TaskInfo] = {t.name: t for t in _TASKS}


def task(name: str) -> TaskInfo:
    if name not in TASKS:
        raise KeyError(f"Unknown task {name!r}; expected one of {', '.join(TASKS)}.")
    return TASKS[name]


def task_names(simulated: bool | None = None) -> tuple[str, ...]:
    """The tasks (only the simulated ones, or only the others, if asked)."""
    return tuple(n for n, t in TASKS.items() if simulated is None or t.simulated == simulated)
