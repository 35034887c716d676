"""Policy configs and training windows for each task: where scenes' data meets the policy.

`build_dataset` asks the task's catalogue entry (`app.catalogue.TaskInfo.dataset`): the cosine
toy generates its trajectories (`cosine_dataset`), the robot tasks read a zarr replay buffer
from `diffcontrol collect` (`robot_dataset`). The method's settings come from its preset row.
"""

from __future__ import annotations

from app.presets import preset
from policy.config import PolicyConfig
from policy.dataset import WindowDataset, load_replay_buffer, select_episodes


def cosine_config(method: str) -> PolicyConfig:
    from scenes.cosine import CosineConfig

    toy = CosineConfig()
    return PolicyConfig(
        method=method,
        task="cosine",
        action_dim=1,
        window=toy.window,
        execution_horizon=toy.execution_horizon,
        state_dim=1,
        vision_width=preset("cosine", method).vision_width,
        method_options=preset("cosine", method).options,
    )


def build_dataset(
    task: str,
    method: str,
    data: str | None,
    episodes: int = 200,
    seed: int = 0,
    episode_range: tuple[int, int] | None = None,
    resample_phrasings: bool | None = None,
) -> tuple[PolicyConfig, WindowDataset]:
    """The policy config for (task, method) and the training windows; `episode_range`
    (first, last), inclusive, keeps only those episodes of a robot task's `data`;
    `resample_phrasings` overrides the preset's (None: the preset's)."""
    from app.catalogue import task as task_info

    if resample_phrasings is None:
        resample_phrasings = preset(task, method).resample_phrasings
    kwargs = {"resample_phrasings": True} if resample_phrasings else {}
    return task_info(task).dataset(
        task, method, data, episodes, seed, episode_range=episode_range, **kwargs
    )


def cosine_dataset(
    task: str,
    method: str,
    data: str | None,
    episodes: int,
    seed: int,
    episode_range: tuple[int, int] | None = None,
) -> tuple[PolicyConfig, WindowDataset]:
    """`episodes` generated cosine trajectories (`data` and `episode_range` are not used:
    there is no dataset to select from)."""
    from scenes import cosine

    config = cosine_config(method)
    arrays = cosine.episodes(episodes, seed=seed)
    dataset = WindowDataset(
        arrays["action"],
        arrays["episode_ends"],
        config.window,
        config.execution_horizon,
        state=arrays["state"],
        full_windows_only=True,
    )
    return config, dataset


def robot_dataset(
    task: str,
    method: str,
    data: str,
    episodes: int | None = None,
    seed: int = 0,
    episode_range: tuple[int, int] | None = None,
    resample_phrasings: bool = False,
) -> tuple[PolicyConfig, WindowDataset]:
    """The windows of a `diffcontrol collect` dataset, or of its episodes `episode_range`
    (first, last; inclusive) only (`episodes`, `seed` are not used), each window's instruction
    drawn afresh from its meaning's training phrasings if `resample_phrasings`."""
    import numpy as np

    from policy.errors import DatasetError
    from policy.language import EMBEDDING_MODEL, TextEncoder
    from scenes import task_config

    keys = ("image", "ee_pose", "target_pos")
    buf = load_replay_buffer(data, keys=keys + _flags(data))
    if episode_range is not None:
        buf = select_episodes(buf, *episode_range, name=f"The dataset at {data}")
    stored_task = buf["attrs"].get("task")
    if stored_task != task:
        raise DatasetError(f"The dataset at {data} is for task {stored_task!r}, not {task!r}.")
    if "instruction" not in buf:
        raise DatasetError(f"The dataset at {data} has no meta/instruction.")
    tc = task_config(task)
    image_size = int(buf["image"].shape[1])
    encoder = TextEncoder()
    instructions = [str(s) for s in buf["instruction"]]
    lang = encoder.encode(instructions)
    config = PolicyConfig(
        method=method,
        task=task,
        action_dim=int(buf["action"].shape[1]),
        window=tc.window,
        execution_horizon=tc.execution_horizon,
        state_dim=int(buf["ee_pose"].shape[1]),
        image_size=image_size,
        lang_dim=int(lang.shape[1]),
        embedding_model=EMBEDDING_MODEL,
        vision_width=preset(task, method).vision_width,
        method_options=preset(task, method).options,
    )
    dataset = WindowDataset(
        buf["action"],
        buf["episode_ends"],
        config.window,
        config.execution_horizon,
        state=buf["ee_pose"],
        image=buf["image"],
        episode_lang=lang,
        target_pos=buf["target_pos"],
        ee_pos=np.asarray(buf["ee_pose"])[:, :3],
        occluded=buf.get("occluded"),
        driven=buf.get("driven"),
        augment=_occlusion_augment(preset(task, method).occlusion_swap, buf),
    )
    if resample_phrasings:
        _resample_phrasings(dataset, task, instructions, encoder)
    return config, dataset


def _resample_phrasings(dataset, task: str, instructions: list[str], encoder) -> None:
    """Let each training window draw its instruction from the training phrasings that mean
    what its episode's recorded instruction means (`WindowDataset.resample_lang`)."""
    from policy.errors import DatasetError

    if task != "drum":
        raise DatasetError(f"Task {task!r} has no paraphrase sets to resample instructions from.")
    from scenes.drum_instructions import CountError, paraphrases

    choices_text = []
    for e, text in enumerate(instructions):
        try:
            choices_text.append(paraphrases(text))
        except CountError as exc:
            raise DatasetError(f"Episode {e}'s instruction cannot be resampled: {exc}") from None
    bank_text = sorted({t for choices in choices_text for t in choices})
    row = {t: i for i, t in enumerate(bank_text)}
    dataset.resample_lang(
        encoder.encode(bank_text), [[row[t] for t in choices] for choices in choices_text]
    )


def _flags(data: str) -> tuple[str, ...]:
    """The per-step flags the dataset has (`occluded`, `driven`; older datasets lack them)."""
    import zarr

    try:
        group = zarr.open_group(str(data), mode="r")
    except Exception:  # noqa: BLE001 - load_replay_buffer says what is wrong with the path
        return ()
    return tuple(k for k in ("occluded", "driven") if f"data/{k}" in group)


def _occlusion_augment(prob: float, buf: dict):
    """The preset's blocked-view swap, or None (see policy/augment.py)."""
    from policy.augment import OcclusionAugment, blocked_frames

    if prob <= 0 or "occluded" not in buf:
        return None
    frames = blocked_frames(buf["image"], buf["occluded"])
    return OcclusionAugment(frames, prob) if len(frames) else None
