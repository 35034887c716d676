"""Is a policy's failure noise or bias? Evaluate it executing its samples' consensus.

    python scripts/drum_consensus.py --samples 8 -- --task drum --method diff_control \
        --count 5 --trials 25 --seed 500 --fast --json
    python scripts/drum_consensus.py --samples 8 --pick mean --blocked-only -- --task duck \
        --method diff_control --occlude --trials 75 --seed 500 --fast --json

runs `diffcontrol eval` with everything after `--`, except that at every replan the policy
draws K windows (one batched call, the same observation and previous window) and executes
one made of them (`--pick`):

- medoid (the default): the window with the least summed distance to the others, each action
  channel scaled by its range in the training data;
- mean: their step-by-step mean;
- coherent: the one closest to the previous window over the steps they share (BID's backward
  coherence, `policy.bid.backward_coherence`, raw units, beta 0.99);
- first: the first of the K, which is plain sampling from another random stream (the null:
  how far the same policy moves when only its noise changes).

If a policy drops a strike now and then by chance (a few samples stop where most go on), the
medoid follows the majority and the count improves; if it goes down, the majority itself
stops early, and the miscount is the model's belief, not its sampling. `--blocked-only` picks
so only where a gated Diff-Control (`transition_when="blocked"`) reads its frame as the
blocked view and has a previous window (the duck behind the board); elsewhere it samples
one window as usual. Not an evaluation protocol: Table II and the counting table execute one
sample.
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


PICKS = ("medoid", "mean", "coherent", "first")


def blocked_with_history(executor, obs, prev_window) -> bool:
    """Whether a gated Diff-Control conditions this replan on a previous window (its own gate,
    `DiffControlPolicy.previous_for`: it has one and reads the frame as the blocked view)."""
    import torch

    policy = executor.policy
    if getattr(policy.options, "transition_when", "always") != "blocked":
        raise SystemExit(
            "error: --blocked-only needs a Diff-Control that uses its transition model only "
            'where blocked (transition_when="blocked"), such as the shipped duck one'
        )
    prev = executor.prev_window if prev_window is None else prev_window
    if prev is None:
        return False
    prev_t = torch.as_tensor(prev)[None]
    return policy.previous_for(executor._obs_batch(obs), prev_t) is not None


def execute_medoids(samples: int, pick: str = "medoid", blocked_only: bool = False) -> None:
    """Make every `WindowExecutor` sample `samples` windows and put the window `pick` makes of
    them first (the window it executes); with `blocked_only`, only at blocked replans."""
    import torch

    from policy.bid import backward_coherence
    from policy.runner import WindowExecutor

    if pick not in PICKS:
        raise ValueError(f"pick should be one of {', '.join(PICKS)}. Got {pick!r}.")
    draw = WindowExecutor.sample

    def sample(self, obs, num_samples=1, prev_window=None, denoising_steps=None):
        if blocked_only and not blocked_with_history(self, obs, prev_window):
            return draw(self, obs, num_samples, prev_window, denoising_steps)
        windows = draw(self, obs, max(samples, num_samples), prev_window, denoising_steps)
        if pick == "mean":
            return np.concatenate([windows.mean(0, keepdims=True), windows])[: max(1, num_samples)]
        if pick == "first":
            return windows[: max(1, num_samples)]
        if pick == "coherent":
            prev = self.prev_window if prev_window is None else prev_window
            if prev is None:  # the episode's first window: nothing to be coherent with
                return windows[: max(1, num_samples)]
            h = self.policy.config.execution_horizon
            distance = backward_coherence(
                torch.from_numpy(windows)[None], torch.from_numpy(prev)[None], h, 0.99
            )[0]
            first = int(distance.argmin())
        else:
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
    p.add_argument(
        "--pick", choices=PICKS, default="medoid", help="what to execute of the K (default medoid)"
    )
    p.add_argument(
        "--blocked-only",
        action="store_true",
        help="pick only where a gated Diff-Control reads its frame as blocked",
    )
    args = p.parse_args(ours)
    if args.samples < 2:
        p.error(
            f"--samples should be at least 2 (one sample is plain evaluation). Got {args.samples}."
        )
    if not theirs:
        p.error("give the `diffcontrol eval` arguments after `--`")
    execute_medoids(args.samples, args.pick, args.blocked_only)
    from app.cli import main as cli

    return cli(["eval", *theirs])


if __name__ == "__main__":
    sys.exit(main())
