"""How often a drum Diff-Control's own window plans another number of strikes than the
demonstration's, one step of its closed loop on the demonstration's path.

For every training window of a drum dataset, the checkpoint samples the window it would have
planned h steps earlier from that step's recorded observation and recorded previous window
(`policy.diff_control.own_previous_windows`, what `diffcontrol train --own-prev-from` trains
on). Each window's strikes are counted in its last W - h steps, the part not executed before
the next replan, as runs of commanded stick heights below the drum head's contact height
(`scripts/drum_stops.py`'s `commanded_strikes`). Printed per strike count N: windows where
either window plans a strike, and how the sampled one's strikes differ from the recorded one's
(-1: one fewer).

    python scripts/drum_own_windows.py --checkpoint assets/checkpoints/drum/diff_control \\
        --data data/drum_counts.zarr

About 4 minutes for the 19994 windows of `data/drum_counts.zarr` at one thread (2-core AMD
EPYC, two training runs beside it).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a drum diff_control checkpoint")
    parser.add_argument("--data", required=True, help="a drum dataset (diffcontrol collect)")
    parser.add_argument("--seed", type=int, default=0, help="the sampling noise's seed")
    args = parser.parse_args()

    import torch
    from tqdm.auto import tqdm

    import scenes
    from app.datasets import build_dataset
    from policy.checkpoint import load_checkpoint
    from policy.dataset import load_replay_buffer
    from policy.diff_control import own_previous_windows
    from scenes.drum_instructions import parse_hit_count
    from scenes.tools import STICK_TIP_RADIUS
    from scripts.drum_stops import commanded_strikes

    torch.set_num_threads(1)
    policy = load_checkpoint(args.checkpoint, method="diff_control", task="drum")
    _, dataset = build_dataset("drum", "diff_control", args.data)
    env = scenes.make("drum")
    env.reset(seed=0)
    contact = float(env.unwrapped.drum_pos[2] + STICK_TIP_RADIUS)
    env.close()
    counts = np.array(
        [parse_hit_count(str(s)) for s in load_replay_buffer(args.data)["instruction"]]
    )
    with tqdm(total=len(dataset), desc="own windows", unit="window") as bar:
        own = own_previous_windows(
            policy, dataset, seed=args.seed, progress=lambda d: bar.update(d - bar.n)
        )
    rows = torch.arange(len(dataset))
    _, inside = dataset.previous_step(rows)
    recorded = dataset.previous_at(dataset.indices[rows])
    h = dataset.execution_horizon
    sampled_n = np.array([commanded_strikes(z, contact) for z in own[:, h:, 2].numpy()])
    recorded_n = np.array([commanded_strikes(z, contact) for z in recorded[:, h:, 2].numpy()])
    count = counts[dataset.episode_of_step[dataset.indices].numpy()]
    keep = inside.numpy() & ((sampled_n > 0) | (recorded_n > 0))
    print(f"{args.checkpoint} on {args.data}, strikes planned after the first {h} steps")
    for n in range(1, 6):
        m = keep & (count == n)
        diff = Counter((sampled_n[m] - recorded_n[m]).tolist())
        other = sum(v for k, v in diff.items() if k != 0)
        share = other / max(1, m.sum())
        print(
            f"N = {n}: {m.sum()} windows, {share:.0%} plan another number of strikes; "
            f"sampled - recorded: {dict(sorted(diff.items()))}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
