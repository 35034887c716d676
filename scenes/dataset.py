"""Expert demonstrations as a zarr store in Diffusion Policy's replay-buffer layout.

    data/image        (N, H, W, 3) uint8   the policy camera at each step
    data/action       (N, 7) float32       the command issued at that step
    data/ee_pose      (N, 7) float32       the end-effector pose observed at that step
    data/target_pos   (N, 3) float32       duck centre / drum-head centre
    data/occluded     (N,) uint8           1 where the occluder board blocked the image
    data/driven       (N,) uint8           1 where another driver, not the expert, commanded
                                           the step (takeover data; not a training target)
    meta/episode_ends (E,) int64           row index one past each episode's last step
    meta/instruction  (E,) str             the episode's instruction
    meta/seed         (E,) int64           the env seed that reproduces the episode
    meta/strategy     (E,) str             the expert's way of doing it ("left"/"right"; "")
    meta/target_hits  (E,) int64           drum only: the strikes the episode was asked for
    attrs: task, image_size, format

Rows are concatenated over episodes. An episode is written data first, then its
instruction and seed, and `meta/episode_ends` last: a collection interrupted at any moment
leaves whole episodes behind, and resuming truncates whatever lies beyond the last recorded
episode end. A dataset written before `data/occluded` and `meta/strategy` existed gains them
on resume (zeros and "": nothing was occluded then), and one from before `data/driven` gains
zeros (the expert commanded every step); readers that do not ask for them never see them.

Occlusion (`occlusion_fraction`): that share of the episodes, drawn per seed, has the
occluder board in front of the camera from a control step in `OCCLUSION_START` for at least
`OCCLUSION_MIN_STEPS` steps (often to the end). Behind the board the expert acts on the true
state ("true-state") or on what it last saw ("last-seen"; `blocked_view`, stored in the
attribute "blocked_view", which a resumed collection must repeat; a dataset without it was
collected "true-state"); the policies can learn to carry on through a blocked view.

Approach noise (duck, `approach_noise`, `ApproachNoise`): DART-style noise on the executed
command while the expert is above the water, the clean command recorded; stored in the
attribute "approach_noise" (none if absent), which a resumed collection must repeat.

Takeover (duck, `Takeover`): DAgger-style data (Ross et al. 2011). A trained policy, which
the caller supplies as a plain callable (app/collect.py; scenes never imports torch), drives
the first K steps of each new episode (K drawn per seed), then the expert takes over from the
policy's last command and finishes; `data/driven` marks the policy's steps. The windows that
start there are not training targets, but they are what a later window's previous window
holds, as in a rollout. Such episodes may be appended to an expert dataset (a copy resumed
with the option): the aggregate of DAgger.

Strike counts (drum, `counts`): the i-th episode of the dataset is asked for
`counts[i % len(counts)]` strikes, so every count gets the same number of demonstrations, and
its instruction is drawn from that count's training paraphrases. The counts are stored in the
attribute "counts" and a resumed collection must use the same ones. A drum dataset from before
counts existed gains `meta/target_hits` filled with 3 on resume (all of its episodes were
three-strike ones).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from scenes.config import task_config
from scenes.drum_instructions import DEFAULT_COUNT, CountError, check_count
from scenes.errors import DatasetError

FORMAT = "diffcontrol-replay-v1"
DATA_KEYS = {"action": 7, "ee_pose": 7, "target_pos": 3}
FRAME_KEYS = ("image", *DATA_KEYS, "occluded", "driven")  # every per-step array under data/
META_KEYS = ("instruction", "seed", "strategy")  # per-episode arrays, before episode_ends
# The share of episodes recorded with the occluder for a while, when collect is not told.
DEFAULT_OCCLUSION_FRACTION = {"duck": 0.5, "drum": 0.0}
OCCLUSION_START = (5, 40)  # the board comes at a control step in this range (inclusive)
OCCLUSION_MIN_STEPS = 10
# A demonstration that fails (rare) is skipped and the next seed is tried, up to this many
# failures in a row before the collection gives up.
MAX_FAILURES_IN_A_ROW = 20
COUNT_KEY = "target_hits"  # per-episode strike count, drum datasets only


@dataclass
class CollectResult:
    path: Path
    episodes: int  # episodes in the dataset now
    new_episodes: int  # recorded by this call
    steps: int  # rows in the dataset now
    skipped_seeds: list[int]  # seeds whose demonstration failed


def _is_dataset(group: zarr.Group) -> bool:
    return group.attrs.get("format") == FORMAT


def open_dataset(path: str | Path) -> zarr.Group:
    """Open an existing dataset read-only; `DatasetError` if `path` is not one."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist.")
    try:
        group = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # zarr raises several types for a non-store path
        raise DatasetError(f"{path} is not a zarr dataset ({exc}).") from exc
    if not _is_dataset(group):
        raise DatasetError(f"{path} is a zarr store but not a diffcontrol dataset.")
    return group


def _valid_episode_count(ends: np.ndarray, rows: int) -> int:
    """How many leading episode ends are consistent (strictly increasing, within the data).

    `resize` extends an array before the new value is written, so a crash in between leaves
    a trailing fill value (0) behind; such entries are not episodes.
    """
    count, last = 0, 0
    for end in ends:
        if end <= last or end > rows:
            break
        count, last = count + 1, int(end)
    return count


def open_for_writing(path: str | Path, task: str, image_size: int) -> zarr.Group:
    """Create a dataset at `path`, or reopen one of the same task and image size for resuming.

    Whatever lies beyond the last whole episode is truncated. Raises `DatasetError` for a
    path that holds something else (a file, a non-dataset folder, another task's dataset).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DatasetError(f"--out {path} is a file, not a dataset folder; choose another path.")
    if path.is_dir() and any(path.iterdir()):
        try:
            group = zarr.open_group(str(path), mode="r+")
        except Exception as exc:
            raise DatasetError(
                f"--out {path} is a folder that is not a zarr dataset; choose another path."
            ) from exc
        if not _is_dataset(group):
            raise DatasetError(
                f"--out {path} is a zarr store but not a diffcontrol dataset; choose another path."
            )
        if group.attrs.get("task") != task:
            raise DatasetError(
                f"--out {path} holds a {group.attrs.get('task')!r} dataset; refusing to add "
                f"{task!r} episodes to it. Choose another path."
            )
        if int(group.attrs.get("image_size", -1)) != image_size:
            raise DatasetError(
                f"--out {path} holds {group.attrs.get('image_size')}-pixel images; resume with "
                f"--image-size {group.attrs.get('image_size')} or choose another path."
            )
        _truncate_to_whole_episodes(group)
        return group

    group = zarr.open_group(str(path), mode="w")
    group.attrs.update({"format": FORMAT, "task": task, "image_size": image_size})
    chunk = 64
    group.create_array(
        "data/image",
        shape=(0, image_size, image_size, 3),
        dtype="uint8",
        chunks=(chunk, image_size, image_size, 3),
    )
    for key, dim in DATA_KEYS.items():
        group.create_array(f"data/{key}", shape=(0, dim), dtype="float32", chunks=(4096, dim))
    group.create_array("data/occluded", shape=(0,), dtype="uint8", chunks=(4096,))
    group.create_array("data/driven", shape=(0,), dtype="uint8", chunks=(4096,))
    group.create_array("meta/instruction", shape=(0,), dtype=str, chunks=(1024,))
    group.create_array("meta/seed", shape=(0,), dtype="int64", chunks=(1024,))
    group.create_array("meta/strategy", shape=(0,), dtype=str, chunks=(1024,))
    if task == "drum":
        group.create_array(f"meta/{COUNT_KEY}", shape=(0,), dtype="int64", chunks=(1024,))
    group.create_array("meta/episode_ends", shape=(0,), dtype="int64", chunks=(1024,))
    return group


def _add_missing_keys(group: zarr.Group, rows: int, count: int) -> None:
    """Give a dataset from before `data/occluded` / `data/driven` / `meta/strategy` those
    arrays."""
    for key in ("occluded", "driven"):
        if f"data/{key}" not in group:
            arr = group.create_array(f"data/{key}", shape=(rows,), dtype="uint8", chunks=(4096,))
            if rows:
                arr[:] = np.zeros(rows, np.uint8)
    if "meta/strategy" not in group:
        arr = group.create_array("meta/strategy", shape=(count,), dtype=str, chunks=(1024,))
        if count:
            arr[:] = np.array([""] * count)
    if group.attrs.get("task") == "drum" and f"meta/{COUNT_KEY}" not in group:
        # every drum episode recorded before counts existed was a three-strike one
        arr = group.create_array(f"meta/{COUNT_KEY}", shape=(count,), dtype="int64", chunks=(1024,))
        if count:
            arr[:] = np.full(count, DEFAULT_COUNT, np.int64)


def _truncate_to_whole_episodes(group: zarr.Group) -> None:
    ends_arr = group["meta/episode_ends"]
    rows = min(group[f"data/{k}"].shape[0] for k in FRAME_KEYS if f"data/{k}" in group)
    ends = ends_arr[:]
    count = _valid_episode_count(ends, rows)
    rows = int(ends[count - 1]) if count else 0
    _add_missing_keys(group, rows, count)
    for key in FRAME_KEYS:
        arr = group[f"data/{key}"]
        if arr.shape[0] != rows:
            arr.resize((rows, *arr.shape[1:]))
    counted = (COUNT_KEY,) if f"meta/{COUNT_KEY}" in group else ()
    for key in (*META_KEYS, *counted, "episode_ends"):
        arr = group[f"meta/{key}"]
        if arr.shape[0] != count:
            arr.resize((count,))


def append_episode(group: zarr.Group, episode: dict[str, Any]) -> None:
    """Append one episode: `image` (T, H, W, 3), `action`/`ee_pose` (T, 7), `target_pos`
    (T, 3), optionally `occluded` and `driven` (T,) (default: none) and `strategy` (str,
    default ""),
    `instruction` (str), `seed` (int), and for a drum dataset `target_hits` (int, default 3).
    `meta/episode_ends` is written last."""
    ends = group["meta/episode_ends"]
    start = int(ends[-1]) if ends.shape[0] else 0
    steps = len(episode["action"])
    flags = {k: episode.get(k, np.zeros(steps, np.uint8)) for k in ("occluded", "driven")}
    for key in FRAME_KEYS:
        arr = group[f"data/{key}"]
        values = np.asarray(flags[key] if key in flags else episode[key])
        arr.resize((start + steps, *arr.shape[1:]))
        arr[start:] = values.astype(arr.dtype)
    count = ends.shape[0]
    meta = [
        ("instruction", np.array([episode["instruction"]])),
        ("seed", np.array([episode["seed"]], dtype=np.int64)),
        ("strategy", np.array([episode.get("strategy", "")])),
    ]
    if f"meta/{COUNT_KEY}" in group:
        meta.append((COUNT_KEY, np.array([episode.get(COUNT_KEY, DEFAULT_COUNT)], np.int64)))
    for key, value in meta:
        arr = group[f"meta/{key}"]
        arr.resize((count + 1,))
        arr[count:] = value
    ends.resize((count + 1,))
    ends[count:] = np.array([start + steps], dtype=np.int64)


MAX_APPROACH_NOISE = 3.0


@dataclass(frozen=True)
class ApproachNoise:
    """Noise injected into the duck expert's executed commands while it approaches (DART,
    Laskey et al. 2017): the arm is pushed off the expert's path and the dataset records the
    expert's clean command there, so a policy sees states off the path with the command that
    brings it back. A correlated offset (an AR(1) process per episode, drawn from its seed) in
    x, y (`xy_m` standard deviation) and yaw (`yaw_rad`), `correlation` per control step,
    times `scale`; it grows only in the expert's `phases` (above the water) and is halved at
    every step after them. docs/scenes.md, "Approach noise"."""

    scale: float = 1.0
    xy_m: float = 0.02
    yaw_rad: float = 0.2
    correlation: float = 0.9
    phases: tuple[str, ...] = ("approach", "wait", "descend")

    def generator(self, seed: int) -> np.random.Generator:
        return np.random.default_rng([seed, 11])  # 11: not the env's, not the occluder's

    def step(self, offset: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The next offset (x, y, yaw) from this one."""
        sigma = self.scale * np.array([self.xy_m, self.xy_m, self.yaw_rad])
        rho = self.correlation
        return rho * offset + np.sqrt(1.0 - rho**2) * sigma * rng.standard_normal(3)


TAKEOVER_STEPS = (8, 24)  # default range of K, the steps the policy drives before the expert


@dataclass(frozen=True)
class Takeover:
    """Another driver commands the first K control steps of each episode, then the expert
    takes over from its last command (`DuckExpert.take_over`) and finishes.

    Attributes:
        drive: `(env, obs, info, step) -> action (7,)`; step 0 begins a new episode (a
            policy resets its state there; `env.unwrapped` has the episode's `instruction`
            and `episode_seed`).
        steps: (lo, hi), K is drawn per seed uniformly in lo..hi (inclusive).
        name: what drives (stored in the dataset's attrs, "takeover").
    """

    drive: Callable[[Any, dict, dict, int], np.ndarray]
    steps: tuple[int, int] = TAKEOVER_STEPS
    name: str = "policy"

    def __post_init__(self) -> None:
        lo, hi = self.steps
        if not 1 <= lo <= hi:
            raise DatasetError(f"takeover steps should be 1 <= lo <= hi, got {lo}-{hi}.")

    def steps_for(self, seed: int) -> int:
        """K for episode `seed`, from the seed alone."""
        rng = np.random.default_rng([seed, 12])  # 12: not the env's, occluder's or noise's
        return int(rng.integers(self.steps[0], self.steps[1] + 1))


def occlusion_interval(seed: int, fraction: float, max_steps: int) -> tuple[int, int] | None:
    """The control steps [start, end) during which episode `seed` has its view blocked, or
    None; drawn from the seed alone, so the same seed is occluded the same way whatever the
    order of collection. `end` may lie past the episode's end (blocked to the end)."""
    rng = np.random.default_rng([seed, 10])  # 10: the perturbation issue; not the env's rng
    if rng.random() >= fraction:
        return None
    start = int(rng.integers(OCCLUSION_START[0], OCCLUSION_START[1] + 1))
    return start, start + int(rng.integers(OCCLUSION_MIN_STEPS, max_steps - start + 1))


def record_episode(
    env: Any,
    policy: Callable,
    seed: int,
    occlusion: tuple[int, int] | None = None,
    options: dict[str, Any] | None = None,
    noise: ApproachNoise | None = None,
    takeover: Takeover | None = None,
) -> tuple[dict[str, Any], dict]:
    """Run one expert episode from `env.reset(seed=seed, options=options)`; returns (episode
    arrays, last info). `options` may ask the drum for `{"target_hits": N}` strikes.

    `occlusion` (start, end): the image observed at steps start..end-1 is rendered with the
    occluder in front of the camera (`env.occluded` is set while the expert chooses those
    steps' actions, so a last-seen expert knows it is blind). The board is parked again when
    the episode ends.

    `noise` (duck): `ApproachNoise` added to the command executed while the expert is in one
    of its phases (halved at each step after them); `action` records the expert's own
    command, and the executed one is not stored.

    `takeover`: its driver commands steps 0..K-1 (marked in `driven`), the expert (which
    must have `take_over`) the rest from the driver's last command. An action that is not a
    finite (7,) pose stops the episode with `DatasetError`.
    """
    blocked = (lambda t: occlusion[0] <= t < occlusion[1]) if occlusion else (lambda t: False)
    unwrapped = env.unwrapped
    unwrapped.set_occluded(blocked(0))  # the occluder survives reset: the frame of step 0
    frames: dict[str, list] = {k: [] for k in FRAME_KEYS}
    offset = np.zeros(3)
    noise_rng = noise.generator(seed) if noise is not None else None
    lead_steps = takeover.steps_for(seed) if takeover is not None else 0
    try:
        obs, info = env.reset(seed=seed, options=options)
        step = 0
        while True:
            if step < lead_steps:
                action = np.asarray(takeover.drive(env, obs, info, step), dtype=np.float64)
                if action.shape != (7,) or not np.all(np.isfinite(action)):
                    raise DatasetError(
                        f"Seed {seed}, step {step}: the takeover driver {takeover.name!r} "
                        f"returned an action of shape {action.shape} that is not a finite (7,) "
                        "pose."
                    )
            else:
                if step == lead_steps and lead_steps:
                    policy.take_over(obs, frames["action"][-1])
                action = policy(obs, info)
            frames["driven"].append(step < lead_steps)
            executed = action
            if noise is not None:
                if getattr(policy, "phase", None) in noise.phases:
                    offset = noise.step(offset, noise_rng)
                else:  # back onto the path over a few steps, not in one jump under water
                    offset = 0.5 * offset
                executed = action.copy()
                executed[[0, 1, 5]] += offset
            frames["image"].append(obs["image"])
            frames["occluded"].append(unwrapped.occluded)
            frames["ee_pose"].append(obs["ee_pose"])
            frames["target_pos"].append(info["target_pos"])
            frames["action"].append(action)
            step += 1
            unwrapped.set_occluded(blocked(step))  # the step renders the next frame
            obs, _, terminated, truncated, info = env.step(executed)
            if terminated or truncated:
                break
    finally:
        unwrapped.set_occluded(False)
    episode = {k: np.stack(v) for k, v in frames.items()}
    episode["occluded"] = episode["occluded"].astype(np.uint8)
    episode["driven"] = episode["driven"].astype(np.uint8)
    episode["instruction"] = unwrapped.instruction
    episode["seed"] = seed
    episode["strategy"] = policy.strategy
    if COUNT_KEY in info:
        episode[COUNT_KEY] = int(info[COUNT_KEY])
    return episode, info


def _check_first_seed(group: zarr.Group, done: int, seed: int, out: str | Path) -> None:
    """A resumed collection must use the --seed it started with (attrs "seed"; older stores:
    the first recorded episode's seed); a new one records it."""
    first = group.attrs.get("seed")
    if first is None and done:
        first = int(group["meta/seed"][0])
    if first is None:
        group.attrs["seed"] = int(seed)
    elif int(first) != seed:
        raise DatasetError(
            f"--out {out} was collected from --seed {first}; resume it with --seed {first} "
            f"or choose another path for --seed {seed}."
        )


def _check_recorded(
    group: zarr.Group, done: int, key: str, value: Any, legacy: Any, flag: str, out: str | Path
) -> None:
    """A resumed collection must repeat the `value` it recorded under attrs[key] (a dataset
    with episodes but without the key was collected with `legacy`); a new one records it."""
    recorded = group.attrs.get(key)
    if recorded is None and done:
        recorded = legacy
    if recorded is None:
        group.attrs[key] = value
    elif recorded != value:
        raise DatasetError(
            f"--out {out} was collected with {flag} {recorded}; resume it with "
            f"{flag} {recorded} or choose another path."
        )


def _strike_counts(task: str, counts: Sequence[int] | None) -> tuple[int, ...]:
    """The drum's strike counts as a tuple (default: 3 only); () for the duck."""
    if task != "drum":
        if counts is not None:
            raise DatasetError(f"--counts applies to the drum, not the {task}.")
        return ()
    try:
        return tuple(check_count(c) for c in (counts or (DEFAULT_COUNT,)))
    except CountError as exc:
        raise DatasetError(f"--counts: {exc}") from None


def _check_counts(group: zarr.Group, counts: tuple[int, ...], done: int, out: str | Path) -> None:
    """A drum dataset is resumed with the counts it was begun with (attribute "counts"; a
    store from before counts existed: 3); a new one records them."""
    if not counts:
        return
    stored = group.attrs.get("counts")
    if stored is None and done:
        stored = [DEFAULT_COUNT]
    if stored is None:
        group.attrs["counts"] = list(counts)
    elif tuple(stored) != counts:
        began = ",".join(str(c) for c in stored)
        raise DatasetError(
            f"--out {out} was collected with --counts {began}; resume it with --counts {began} "
            "or choose another path."
        )


def collect(
    task: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    image_size: int = 96,
    progress: bool = True,
    on_episode: Callable[[int], None] | None = None,
    occlusion_fraction: float | None = None,
    counts: Sequence[int] | None = None,
    blocked_view: str = "true-state",
    approach_noise: float = 0.0,
    takeover: Takeover | None = None,
    duck_approach: str = "side",
) -> CollectResult:
    """Record successful expert demonstrations until the dataset holds `episodes` of them.

    Seeds are tried in order from `seed`; a resumed collection continues after the last
    recorded seed. `on_episode(count)` is called after each episode is stored.
    `occlusion_fraction`: the share of episodes with the view blocked for a while (see
    `occlusion_interval`; default `DEFAULT_OCCLUSION_FRACTION[task]`).
    `counts` (drum): the strike counts, taken in turn episode by episode (default: 3 only).
    `blocked_view`: what the duck expert acts on behind the board (`BLOCKED_VIEWS`).
    `duck_approach`: how the duck expert reaches the side it drew (`DUCK_APPROACHES`;
    stored in attrs "duck_approach", which a resumed collection must repeat).
    `approach_noise`: the scale of `ApproachNoise` on the duck's executed commands (0: none).
    `takeover` (duck): a driver commands each new episode's first steps (`Takeover`); a
    dataset may mix such episodes with pure ones, and attrs "takeover" lists from which
    episode on which driver drove.
    """
    from scenes import expert, make
    from scenes.experts import BLOCKED_VIEWS, DUCK_APPROACHES

    config = task_config(task)  # rejects unknown tasks before touching the disk
    if episodes < 1:
        raise DatasetError(f"--episodes must be at least 1, got {episodes}.")
    if occlusion_fraction is None:
        occlusion_fraction = DEFAULT_OCCLUSION_FRACTION[task]
    if not 0.0 <= occlusion_fraction <= 1.0:
        raise DatasetError(
            f"--occlusion-fraction must be between 0 and 1, got {occlusion_fraction}."
        )
    if blocked_view not in BLOCKED_VIEWS:
        raise DatasetError(
            f"--blocked-view must be one of {', '.join(BLOCKED_VIEWS)}, got {blocked_view!r}."
        )
    if duck_approach not in DUCK_APPROACHES:
        raise DatasetError(
            f"--duck-approach must be one of {', '.join(DUCK_APPROACHES)}, got {duck_approach!r}."
        )
    if duck_approach != "side" and task != "duck":
        raise DatasetError("--duck-approach applies to the duck expert only.")
    approach_noise = float(approach_noise)
    if not (np.isfinite(approach_noise) and 0.0 <= approach_noise <= MAX_APPROACH_NOISE):
        raise DatasetError(
            f"--approach-noise must be between 0 and {MAX_APPROACH_NOISE:g}, got {approach_noise}."
        )
    if approach_noise and task != "duck":
        raise DatasetError("--approach-noise applies to the duck expert only.")
    noise = ApproachNoise(scale=approach_noise) if approach_noise else None
    if takeover is not None and task != "duck":
        raise DatasetError("--takeover-from applies to the duck expert only.")
    if takeover is not None and noise is not None:
        raise DatasetError("--takeover-from and --approach-noise do not go together.")
    counts = _strike_counts(task, counts)
    group = open_for_writing(out, task, image_size)
    done = group["meta/episode_ends"].shape[0]
    _check_first_seed(group, done, seed, out)
    next_seed = int(group["meta/seed"][-1]) + 1 if done else seed
    _check_counts(group, counts, done, out)
    _check_recorded(group, done, "blocked_view", blocked_view, "true-state", "--blocked-view", out)
    _check_recorded(group, done, "approach_noise", approach_noise, 0.0, "--approach-noise", out)
    if task == "duck":
        _check_recorded(group, done, "duck_approach", duck_approach, "side", "--duck-approach", out)
    if takeover is not None and done < episodes:
        history = list(group.attrs.get("takeover", []))
        history.append(
            {"first_episode": done, "driver": takeover.name, "steps": list(takeover.steps)}
        )
        group.attrs["takeover"] = history
    env = make(task, image_size=image_size)
    policy = expert(env, blocked_view=blocked_view, approach=duck_approach)
    skipped: list[int] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, initial=min(done, episodes), desc=f"collect {task}", unit="ep")
    new = 0
    failures = 0
    try:
        while done < episodes:
            occlusion = occlusion_interval(next_seed, occlusion_fraction, config.max_episode_steps)
            options = {COUNT_KEY: counts[done % len(counts)]} if counts else None
            episode, info = record_episode(
                env, policy, next_seed, occlusion, options, noise, takeover
            )
            if info["success"]:
                append_episode(group, episode)
                done += 1
                new += 1
                failures = 0
                if bar is not None:
                    bar.update(1)
                if on_episode is not None:
                    on_episode(done)
            else:
                skipped.append(next_seed)
                failures += 1
                if failures >= MAX_FAILURES_IN_A_ROW:
                    raise DatasetError(
                        f"The {task} expert failed {failures} times in a row "
                        f"(last seed {next_seed}: {info['failure']})."
                    )
            next_seed += 1
    finally:
        if bar is not None:
            bar.close()
        env.close()
    steps = int(group["meta/episode_ends"][-1]) if done else 0
    return CollectResult(Path(out), done, new, steps, skipped)
