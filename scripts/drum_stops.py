"""Why a drum policy stops early: how many strikes it commanded, and where it stopped.

Runs the protocol's evaluation seeds for one strike count N (the same seeds as `diffcontrol
eval --task drum --count N`) and reads each closed-loop episode two ways:

- the strikes it *commanded*: runs of commanded stick heights below the drum head's contact
  height, beside the hits the drum *registered*. Equal counts mean the policy struck too few
  times; more commanded than registered means glancing strikes;
- for an episode that ended with fewer than N hits and at least one: the first replan after a
  hit whose new window commands no strike, and whether the previous window (the one it is
  conditioned on) commanded one. "hover only" there means it stayed at hover because its
  condition showed hover; "held a strike" means it ended the count right after a strike.

    python scripts/drum_stops.py --checkpoint runs/drum_w24h12/diff_control --count 5

It uses the fast path (the same trials as eager on the machines measured, docs/bench.md).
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


def commanded_strikes(z: np.ndarray, contact: float) -> int:
    """Runs of commanded heights below `contact` (each run one strike)."""
    below = np.asarray(z, dtype=float) < contact
    return int(below[0]) + int(np.sum(below[1:] & ~below[:-1]))


def first_stop(replans: list[tuple[int, bool, bool]], n: int) -> bool | None:
    """replans: (hits so far, previous window commands a strike, new window commands one) per
    replan. The first replan after a hit, with fewer than n hits, whose new window commands
    no strike: True if its previous window commanded one, False if it was hover only; None if
    there is none."""
    for hits, prev_strikes, new_strikes in replans:
        if 1 <= hits < n and not new_strikes:
            return prev_strikes
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a drum diff_control checkpoint")
    parser.add_argument("--method", default="diff_control")
    parser.add_argument("--count", type=int, required=True, help="strikes asked for, 1-5")
    parser.add_argument("--trials", type=int, default=25)
    args = parser.parse_args()

    from app.catalogue import task as task_info
    from app.checkpoints import load_executor
    from app.episode import Episode, PolicyDriver
    from scenes.tools import STICK_TIP_RADIUS

    info = task_info("drum")
    executor = load_executor("drum", args.method, checkpoint=args.checkpoint, fast=True)
    env = info.make_env(image_size=executor.config.image_size or 96, target_hits=args.count)
    contact = float(env.unwrapped.drum_pos[2] + STICK_TIP_RADIUS)

    def strikes(window) -> bool:
        return window is not None and commanded_strikes(np.asarray(window)[:, 2], contact) > 0

    pairs: Counter = Counter()
    stops: Counter = Counter()
    for seed in info.protocol.seeds(0, args.trials):
        z: list[float] = []
        replans: list[tuple[int, bool, bool]] = []

        def observe(event, z=z, replans=replans) -> None:
            if event.action is not None:
                z.append(float(event.action[2]))
            plan = event.plan
            if event.replanned and plan is not None and plan.window is not None:
                hits = int(event.info.get("hits", 0))
                replans.append((hits, strikes(plan.prev_window), strikes(plan.window)))

        episode = Episode(env, PolicyDriver(executor), seed, observer=observe)
        while not episode.step().done:
            pass
        hits = int(episode.info.get("hits", 0))
        pairs[(commanded_strikes(np.asarray(z), contact), hits)] += 1
        if hits < args.count:
            stop = None if hits == 0 else first_stop(replans, args.count)
            stops[
                {None: "no hit or no stop found", True: "held a strike", False: "hover only"}[stop]
            ] += 1
    env.close()
    print(f"N = {args.count}, {args.trials} trials, {args.checkpoint}")
    print("(commanded strikes, registered hits): trials", dict(sorted(pairs.items())))
    print("early stops by the previous window at the stopping replan:", dict(stops))
    return 0


if __name__ == "__main__":
    sys.exit(main())
