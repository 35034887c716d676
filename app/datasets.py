"""Policy configs and training windows for each task: where scenes' data meets the policy."""

from __future__ import annotations

from app.presets import VISION_WIDTH, method_options
from policy.config import PolicyConfig
from policy.dataset import WindowDataset, load_replay_buffer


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
        method_options=method_options("cosine", method),
    )


def build_dataset(
    task: str, method: str, data: str | None, episodes: int = 200, seed: int = 0
) -> tuple[PolicyConfig, WindowDataset]:
    """The policy config for (task, method) and the training windows."""
    if task == "cosine":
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
    return robot_dataset(task, method, data)


def robot_dataset(task: str, method: str, data: str) -> tuple[PolicyConfig, WindowDataset]:
    import numpy as np

    from policy.errors import DatasetError
    from policy.language import EMBEDDING_MODEL, TextEncoder
    from scenes import task_config

    keys = ("image", "ee_pose", "target_pos")
    buf = load_replay_buffer(data, keys=keys + (("occluded",) if _has_occluded(data) else ()))
    stored_task = buf["attrs"].get("task")
    if stored_task != task:
        raise DatasetError(f"The dataset at {data} is for task {stored_task!r}, not {task!r}.")
    if "instruction" not in buf:
        raise DatasetError(f"The dataset at {data} has no meta/instruction.")
    tc = task_config(task)
    image_size = int(buf["image"].shape[1])
    lang = TextEncoder().encode([str(s) for s in buf["instruction"]])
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
        vision_width=VISION_WIDTH,
        method_options=method_options(task, method),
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
        augment=_occlusion_augment(task, buf),
    )
    return config, dataset


def _has_occluded(data: str) -> bool:
    import zarr

    return "data/occluded" in zarr.open_group(str(data), mode="r")


def _occlusion_augment(task: str, buf: dict):
    """The blocked-view swap of `app.presets.OCCLUSION_SWAP`, or None (see policy/augment.py)."""
    from app.presets import OCCLUSION_SWAP
    from policy.augment import OcclusionAugment, blocked_frames

    prob = OCCLUSION_SWAP.get(task, 0.0)
    if prob <= 0 or "occluded" not in buf:
        return None
    frames = blocked_frames(buf["image"], buf["occluded"])
    return OcclusionAugment(frames, prob) if len(frames) else None
