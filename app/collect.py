"""`diffcontrol collect`: record scripted-expert demonstrations into a zarr dataset.

    diffcontrol collect --task duck --out data/duck.zarr
    diffcontrol collect --task drum --counts 1,2,3,4,5 --episodes 300 --out data/drum_counts.zarr

Defaults: 300 duck episodes (Table I has 50; docs/scenes.md says why more), 150 drum. Interrupted collections
keep their whole episodes; running the same command again resumes them.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from app.cli import seed_type


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from app.catalogue import task_names
    from scenes.experts import BLOCKED_VIEWS, DUCK_APPROACHES

    parser.add_argument(
        "--task", required=True, choices=task_names(simulated=True), help="which task"
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes the dataset should hold (default: 300 duck, 150 drum)",
    )
    parser.add_argument("--out", required=True, help="dataset path (a .zarr folder)")
    parser.add_argument(
        "--seed",
        type=seed_type,
        default=0,
        help="first env seed (default 0); a resumed collection must use the one it began with",
    )
    parser.add_argument(
        "--image-size", type=int, default=96, help="camera image side in pixels (96; 224)"
    )
    parser.add_argument(
        "--occlusion-fraction",
        type=float,
        default=None,
        help="share of episodes in which the occluder blocks the camera from a random step "
        "(5-40) for 10 steps or more; recorded per frame in data/occluded (default: 0.5 "
        "duck, 0 drum)",
    )
    parser.add_argument(
        "--blocked-view",
        choices=BLOCKED_VIEWS,
        default="true-state",
        help="what the duck expert acts on behind the board: the simulator's duck "
        "(true-state, the default) or where it last saw it (last-seen), as a person whose view "
        "is blocked; stored in the dataset, a resume must repeat it",
    )
    parser.add_argument(
        "--duck-approach",
        choices=DUCK_APPROACHES,
        default="side",
        help="how the duck expert reaches the side it drew: head for it from the first step "
        "(side, the default) or first bring the bowl over the duck, both sides alike, and "
        "swing out and down to the side from there (over; docs/scenes.md); stored in the "
        "dataset, a resume must repeat it",
    )
    parser.add_argument(
        "--approach-noise",
        type=float,
        default=0.0,
        help="duck: DART-style noise on the executed command while the expert approaches, as "
        "a scale of 2 cm in x/y and 0.2 rad in yaw (0: off, the default; at most 3); the "
        "dataset records the expert's clean command; stored, a resume must repeat it",
    )
    parser.add_argument(
        "--takeover-from",
        metavar="CHECKPOINT",
        help="duck: DAgger-style data. This trained policy drives the first K steps of each "
        "new episode, then the scripted expert takes over from its last command and finishes; "
        "data/driven marks the policy's steps, which are not training targets. Resume a copy "
        "of an expert dataset with it to aggregate (docs/scenes.md, 'Takeover')",
    )
    parser.add_argument(
        "--takeover-steps",
        type=_step_range,
        default=None,
        metavar="A-B",
        help="with --takeover-from: K is drawn per seed uniformly in A..B (default 8-24)",
    )
    parser.add_argument(
        "--counts",
        help="drum: strike counts, comma-separated (e.g. 1,2,3,4,5), taken in turn episode by "
        "episode, each episode's instruction drawn from its count's paraphrases; recorded in "
        "meta/target_hits (default: 3, the paper's task)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from app.cli import CliError
    from scenes.config import task_config
    from scenes.dataset import collect

    episodes = (
        args.episodes if args.episodes is not None else task_config(args.task).default_episodes
    )
    if episodes < 1:
        raise CliError(f"--episodes must be at least 1, got {episodes}.")
    if not 16 <= args.image_size <= 480:
        raise CliError(f"--image-size must be between 16 and 480, got {args.image_size}.")
    fraction = args.occlusion_fraction
    if fraction is not None and not 0.0 <= fraction <= 1.0:
        raise CliError(f"--occlusion-fraction must be between 0 and 1, got {fraction}.")
    counts = _counts(args.task, args.counts)
    if args.takeover_steps is not None and not args.takeover_from:
        raise CliError("--takeover-steps goes with --takeover-from CHECKPOINT.")
    if args.takeover_from and args.task != "duck":
        raise CliError("--takeover-from applies to the duck, not the drum.")
    if args.takeover_from and args.approach_noise:
        raise CliError("--takeover-from and --approach-noise do not go together.")
    takeover = _takeover(args) if args.takeover_from else None  # a bad checkpoint writes nothing
    _check_writable(Path(args.out))
    result = collect(
        args.task,
        episodes,
        args.out,
        seed=args.seed,
        image_size=args.image_size,
        progress=not args.no_progress,
        occlusion_fraction=args.occlusion_fraction,
        counts=counts,
        blocked_view=args.blocked_view,
        approach_noise=args.approach_noise,
        takeover=takeover,
        duck_approach=args.duck_approach,
    )
    skipped = f", {len(result.skipped_seeds)} failed seeds skipped" if result.skipped_seeds else ""
    print(
        f"{result.path}: {result.episodes} {args.task} episodes, {result.steps} steps "
        f"({result.new_episodes} new{skipped})"
    )
    return 0


class PolicyLead:
    """A trained policy as the driver of a takeover episode's first steps
    (`scenes.dataset.Takeover.drive`): the evaluation's `app.episode.PolicyDriver`, one plan
    every h steps, Diff-Control conditioned on its own previous window, with the camera as
    the collection renders it."""

    def __init__(self, driver, encoder) -> None:
        self.driver, self.encoder = driver, encoder
        self.queue: list = []
        self.lang = None

    def __call__(self, env, obs: dict, info: dict, step: int):
        if step == 0:
            unwrapped = env.unwrapped
            self.driver.reset(env, int(unwrapped.episode_seed))
            self.lang = self.encoder.encode_one(unwrapped.instruction)
            self.queue = []
        if not self.queue:
            self.queue = list(self.driver.plan(obs, info, self.lang, step).actions)
        return self.queue.pop(0)


def _takeover(args: argparse.Namespace):
    """The `Takeover` of --takeover-from / --takeover-steps (one line for a bad checkpoint)."""
    from app.checkpoints import load_executor
    from app.cli import CliError
    from app.episode import PolicyDriver
    from policy.checkpoint import read_checkpoint_config
    from policy.errors import CheckpointError
    from policy.language import get_text_encoder
    from scenes.dataset import TAKEOVER_STEPS, Takeover

    try:
        method = read_checkpoint_config(args.takeover_from)["method"]
        executor = load_executor(args.task, method, checkpoint=args.takeover_from, fast=True)
    except CheckpointError as exc:
        raise CliError(f"--takeover-from: {exc}") from None
    lead = PolicyLead(PolicyDriver(executor), get_text_encoder())
    steps = args.takeover_steps or TAKEOVER_STEPS
    return Takeover(drive=lead, steps=steps, name=f"{method} {args.takeover_from}")


def _step_range(text: str) -> tuple[int, int]:
    """argparse type of --takeover-steps: "8-24" -> (8, 24)."""
    try:
        lo, hi = (int(x) for x in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A-B (e.g. 8-24), got {text!r}") from None
    if not 1 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"expected 1 <= A <= B, got {text!r}")
    return lo, hi


def _counts(task: str, text: str | None) -> tuple[int, ...] | None:
    """--counts "1,2,3" as (1, 2, 3); one line for anything else."""
    from app.cli import CliError
    from scenes.drum_instructions import CountError, check_count

    if text is None:
        return None
    if task != "drum":
        raise CliError(f"--counts applies to the drum, not the {task}.")
    try:
        return tuple(check_count(int(c)) for c in text.split(","))
    except (ValueError, CountError):
        raise CliError(
            f"--counts should be strike counts from 1 to 5, comma-separated (e.g. 1,2,3,4,5), "
            f"got {text!r}."
        ) from None


def _check_writable(out: Path) -> None:
    """One line, not a traceback from zarr, for an --out that cannot be written."""
    from app.cli import CliError

    try:
        if not out.exists():
            out.mkdir(parents=True)
    except OSError as exc:
        raise CliError(f"cannot create --out {out}: {exc.strerror or exc}") from None
    if out.is_dir() and not os.access(out, os.W_OK):
        raise CliError(f"--out {out} is not writable.")
