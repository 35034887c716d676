"""The duck's multimodality (issue 11): the demonstrations' scoop paths seen from above,
coloured by strategy, beside each method's sampled windows at one evaluation scene.

    python scripts/duck_paths_figure.py [--data data/duck_v3.zarr] [--seed 0] [--samples 16]
        [--out docs/results/duck_paths.png] [--checkpoints DIR]

Every path is drawn in the duck's frame: the duck at the origin, the x axis from where the
ladle starts towards the duck, so "left" and "right" (the side the bowl comes round the duck
from, `meta/strategy`) are the two sides of that axis. Left panel: the dataset's commanded
positions over each demonstration's first 40 steps. Other panels, one per method: the
windows it samples at evaluation seed 10000 + SEED (top row: the first window, from the
reset; bottom row: the second, after executing h actions of the first, when Diff-Control and
BC-Z LSTM also read the previous window). The diffusion methods should put their samples on
the strategies; the regression baselines have one window, which they are expected to put
between them.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ.setdefault("MUJOCO_GL", "egl")

METHODS = ("diff_control", "diffusion_policy", "bcz_lstm", "image_bc", "modattn")
NAMES = {
    "diff_control": "Diff-Control",
    "diffusion_policy": "Diffusion Policy",
    "bcz_lstm": "BC-Z LSTM",
    "image_bc": "Image-BC",
    "modattn": "ModAttn",
}
STRATEGY_COLOURS = {"left": "#1f77b4", "right": "#ff7f0e"}
DATA_STEPS = 40


def duck_frame(start_xy: np.ndarray, duck_xy: np.ndarray):
    """Map (N, 2) world x, y to the duck's frame (duck at 0, x from the start to the duck)."""
    u = (duck_xy - start_xy) / max(float(np.linalg.norm(duck_xy - start_xy)), 1e-6)
    n = np.array([-u[1], u[0]])

    def to_frame(xy: np.ndarray) -> np.ndarray:
        d = np.asarray(xy)[..., :2] - duck_xy
        return np.stack([d @ u, d @ n], axis=-1)

    return to_frame


def dataset_paths(path: str) -> list[tuple[str, np.ndarray]]:
    """(strategy, (T, 2) path in the duck's frame, metres) per demonstration."""
    import zarr

    from policy.dataset import load_replay_buffer

    buf = load_replay_buffer(path, keys=("ee_pose", "target_pos"))

    root = zarr.open_group(str(path), mode="r")
    ends = buf["episode_ends"]
    strategy = (
        [str(s) for s in root["meta/strategy"][: len(ends)]]
        if "meta/strategy" in root
        else ["unknown"] * len(ends)
    )
    starts = np.concatenate([[0], ends[:-1]])
    out = []
    for i, (a, b) in enumerate(zip(starts, ends, strict=True)):
        to_frame = duck_frame(buf["ee_pose"][a, :2], buf["target_pos"][a, :2])
        out.append((strategy[i], to_frame(buf["action"][a : min(b, a + DATA_STEPS), :2])))
    return out


def sampled_windows(method: str, checkpoint: Path | None, seed: int, samples: int):
    """((N, W, 2) first windows, (N, W, 2) second windows) in the duck's frame."""
    import scenes
    from app.checkpoints import load_executor
    from app.episode import Episode, PolicyDriver, SamplerSettings

    executor = load_executor("duck", method, checkpoint=checkpoint, seed=seed)
    env = scenes.make("duck", image_size=executor.config.image_size or 96)
    try:
        driver = PolicyDriver(executor, SamplerSettings(num_samples=samples))
        episode = Episode(env, driver, seed)
        to_frame = duck_frame(episode.obs["ee_pose"][:2], env.unwrapped.duck_pos[:2])
        windows = []
        while len(windows) < 2 and not episode.done:
            event = episode.step()
            if event.replanned:
                windows.append(to_frame(np.asarray(event.plan.samples)[..., :2]))
        return windows[0], windows[1]
    finally:
        env.close()


def duck_paths_figure(
    data: str, checkpoints: Path | None, seed: int, samples: int, out: str | Path
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = dataset_paths(data)
    fig, axes = plt.subplots(
        2, len(METHODS) + 1, figsize=(2.6 * (len(METHODS) + 1), 5.4), sharex=True, sharey=True
    )
    for row in range(2):
        ax = axes[row, 0]
        for strategy, p in paths:
            ax.plot(
                p[:, 0] * 100,
                p[:, 1] * 100,
                color=STRATEGY_COLOURS.get(strategy, "k"),
                lw=0.6,
                alpha=0.5,
            )
        counts = {s: sum(1 for t, _ in paths if t == s) for s in STRATEGY_COLOURS}
        ax.set_title(
            "demonstrations\n" + ", ".join(f"{s} {n}" for s, n in counts.items()), fontsize=8
        )
    for col, method in enumerate(METHODS, start=1):
        ckpt = checkpoints / method if checkpoints is not None else None
        first, second = sampled_windows(method, ckpt, 10_000 + seed, samples)
        for row, windows in enumerate((first, second)):
            ax = axes[row, col]
            for _, p in paths:
                ax.plot(p[:, 0] * 100, p[:, 1] * 100, color="0.85", lw=0.5)
            for w in windows:
                ax.plot(w[:, 0] * 100, w[:, 1] * 100, color="#2ca02c", lw=1.0, alpha=0.7)
                ax.plot(w[-1, 0] * 100, w[-1, 1] * 100, "o", color="#2ca02c", ms=2.5)
            which = "first window" if row == 0 else "second window"
            ax.set_title(f"{NAMES[method]}\n{which}, {len(windows)} sampled", fontsize=8)
    for ax in axes.flat:
        ax.plot(0, 0, "*", color="gold", ms=10, mec="k", mew=0.5)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("towards the duck (cm)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("side (cm)", fontsize=8)
    fig.suptitle(
        f"Duck scoop paths from above (duck = star): demonstrations by strategy, and each "
        f"method's windows at evaluation seed {10_000 + seed}",
        fontsize=9,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/duck_v3.zarr", help="duck dataset (zarr)")
    parser.add_argument(
        "--checkpoints",
        type=Path,
        help="folder with one checkpoint per method (default: the shipped ones)",
    )
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed offset")
    parser.add_argument("--samples", type=int, default=16, help="windows per replan")
    parser.add_argument("--out", default="docs/results/duck_paths.png")
    args = parser.parse_args()
    print(duck_paths_figure(args.data, args.checkpoints, args.seed, args.samples, args.out))


if __name__ == "__main__":
    main()
