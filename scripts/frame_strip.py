"""Write a strip of policy-camera frames over one expert episode of each task.

    python scripts/frame_strip.py [--size 224] [--frames 8] [--seed 3]

writes docs/img/frames_duck.png and docs/img/frames_drum.png (frames evenly spaced over the
episode, each labelled with its step and the task's progress: duck height or hit count).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from app import catalogue  # noqa: E402
from app.episode import Episode, ExpertDriver  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "docs" / "img"


def record(task: str, size: int, seed: int) -> tuple[list[np.ndarray], list[str]]:
    """Every frame of one expert episode (the reset's included) and its label."""
    frames, labels = [], []

    def keep(event) -> None:
        frames.append(event.obs["image"])
        labels.append(_label(task, event.step, event.info))

    env = catalogue.task(task).make_env(image_size=size)
    try:
        Episode(env, ExpertDriver(), seed, observer=keep, render_every_step=True).run()
    finally:
        env.close()
    return frames, labels


def _label(task: str, step: int, info: dict) -> str:
    if task == "drum":
        return f"t={step}  hits={info['hits']}"
    return f"t={step}  h={100 * info['duck_height']:+.1f} cm"


def pick(task: str, frames: list, labels: list, count: int) -> list[int]:
    if task == "drum":
        # Show the story: start, hover before the first strike, each strike, the final rest.
        hits = [int(lab.split("hits=")[1]) for lab in labels]
        firsts = [hits.index(k) for k in (1, 2, 3) if k in hits]
        before = max(firsts[0] - 3, 0) if firsts else 0
        idx = [0, len(frames) // 6, before, *firsts, len(frames) - 1]
        idx = sorted(set(idx))
        while len(idx) < count:
            gaps = np.diff(idx)
            g = int(np.argmax(gaps))
            idx.insert(g + 1, idx[g] + gaps[g] // 2)
        return idx[:count]
    return np.linspace(0, len(frames) - 1, count).round().astype(int).tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for task in catalogue.task_names(simulated=True):
        frames, labels = record(task, args.size, args.seed)
        idx = pick(task, frames, labels, args.frames)
        fig, axes = plt.subplots(1, len(idx), figsize=(2.0 * len(idx), 2.3), dpi=100)
        for ax, i in zip(axes, idx, strict=True):
            ax.imshow(frames[i])
            ax.set_title(labels[i], fontsize=8)
            ax.axis("off")
        fig.tight_layout(pad=0.3)
        path = OUT / f"frames_{task}.png"
        fig.savefig(path)
        plt.close(fig)
        print(f"{path}: {len(idx)} of {len(frames)} frames")


if __name__ == "__main__":
    main()
