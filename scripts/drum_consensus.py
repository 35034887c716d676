"""Is a policy's miscount noise or bias? Evaluate it executing its samples' consensus.

    python scripts/drum_consensus.py --samples 8 -- --task drum --method diff_control \
        --count 5 --trials 25 --seed 500 --fast --json

runs `diffcontrol eval` with everything after `--`, except that at every replan the policy
draws K windows (one batched call, the same observation and previous window) and executes
their medoid: the window with the least summed distance to the others, each action channel
scaled by its range in the training data. If a policy drops a strike now and then by chance
(a few samples stop where most go on), the medoid follows the majority and the count improves;
if it goes down, the majority itself stops early, and the miscount is the model's belief, not
its sampling. Not an evaluation protocol: Table II and the counting table execute one sample.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def medoid(windows: np.ndarray, scale: np.ndarray) -> int:
    """Index of the window (N, W, A) with the least summed distance to the others, channel a
    divided by scale[a]."""
    z = np.asarray(windows, dtype=np.float64) / np.asarray(scale, dtype=np.float64)
    flat = z.reshape(len(z), -1)
    dist = np.sqrt(((flat[:, None] - flat[None]) ** 2).sum(-1))
    return int(dist.sum(1).argmin())


def execute_medoids(samples: int) -> None:
    """Make every `WindowExecutor` sample `samples` windows and put their medoid first (the
    window it executes)."""
    import torch

    from policy.runner import WindowExecutor

    draw = WindowExecutor.sample

    def sample(self, obs, num_samples=1, prev_window=None, denoising_steps=None):
        windows = draw(self, obs, max(samples, num_samples), prev_window, denoising_steps)
        # in the policy's normalised units: each channel scaled by its range in the data
        scaled = self.policy.action_normalizer.normalize(torch.from_numpy(windows)).numpy()
        first = medoid(scaled, np.ones(windows.shape[-1]))
        order = [first, *(i for i in range(len(windows)) if i != first)]
        return windows[order][: max(1, num_samples)]

    WindowExecutor.sample = sample


def main(argv: list[str] | None = None) -> int:
    from app.cli import wrapper_arguments

    ours, theirs = wrapper_arguments(argv)
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--samples", type=int, default=8, help="windows drawn per replan (K)")
    args = p.parse_args(ours)
    if args.samples < 2:
        p.error(
            f"--samples should be at least 2 (one sample is plain evaluation). Got {args.samples}."
        )
    if not theirs:
        p.error("give the `diffcontrol eval` arguments after `--`")
    execute_medoids(args.samples)
    from app.cli import main as cli

    return cli(["eval", *theirs])


if __name__ == "__main__":
    sys.exit(main())
