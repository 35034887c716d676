"""The duck dataset's scoop paths seen from above, coloured by the expert's strategy.

    python scripts/duck_paths.py data/duck_v3.zarr --out duck_strategies.png

Each path is the bowl centre (ee_pose x, y) of one episode, relative to where the duck was at
the start and turned so that the line robot -> duck points up: the "left" demonstrations
come round one side, the "right" ones round the other, and nothing comes straight at the
duck. Their mean (black) starts a few cm from the duck. Prints the count per strategy.
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from scenes.dataset import open_dataset  # noqa: E402

COLOURS = {"left": "tab:blue", "right": "tab:orange", "": "tab:grey"}


def scene_frame_paths(group) -> list[tuple[str, np.ndarray]]:
    """(strategy, (T, 2) bowl path in cm) per episode, in the frame of the duck's start: origin
    at the duck, +y along robot -> duck."""
    ends = group["meta/episode_ends"][:]
    pose, duck = group["data/ee_pose"][:, :2], group["data/target_pos"][:, :2]
    strategies = group["meta/strategy"][:] if "meta/strategy" in group else [""] * len(ends)
    out = []
    for start, end, strategy in zip(np.r_[0, ends[:-1]], ends, strategies, strict=True):
        origin = duck[start]
        angle = np.arctan2(origin[1], origin[0])
        c, s = np.cos(np.pi / 2 - angle), np.sin(np.pi / 2 - angle)
        rel = pose[start:end] - origin
        out.append((str(strategy), 100 * rel @ np.array([[c, s], [-s, c]])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("--out", default="duck_strategies.png")
    args = parser.parse_args()
    paths = scene_frame_paths(open_dataset(args.dataset))
    fig, ax = plt.subplots(figsize=(5, 5))
    for strategy, path in paths:
        ax.plot(path[:, 0], path[:, 1], color=COLOURS.get(strategy, "tab:grey"), lw=0.8, alpha=0.5)
    steps = min(len(p) for _, p in paths)
    for name in ("left", "right"):
        ax.plot([], [], color=COLOURS[name], label=name)
    mean = np.mean([p[:steps] for _, p in paths], axis=0)
    ax.plot(mean[:, 0], mean[:, 1], color="black", lw=2, label="mean of all")
    ax.add_patch(plt.Circle((0, 0), 3.4, color="gold", label="duck at the start"))
    ax.set_aspect("equal")
    ax.set_xlim(-25, 25)
    ax.set_ylim(-30, 20)
    ax.set_xlabel("cm, across the line robot -> duck")
    ax.set_ylabel("cm, along it")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{len(paths)} duck demonstrations seen from above")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    counts = {s: sum(1 for t, _ in paths if t == s) for s in sorted({t for t, _ in paths})}
    print(f"{args.out}: {counts}")


if __name__ == "__main__":
    main()
