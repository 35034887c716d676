"""Success rate and episode length of the scripted experts over many seeds.

    python scripts/expert_success.py [--seeds 100] [--task duck drum] [--quiet-time S]
                                     [--counts 1,2,3,4,5]

Prints one line per task (per strike count for the drum); the camera is off (it does not
change the physics).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.catalogue import task
from app.episode import Episode, ExpertDriver
from scenes.drum_instructions import check_count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--task", nargs="+", default=["duck", "drum"])
    parser.add_argument(
        "--quiet-time",
        type=float,
        help="drum: the hit counter's quiet time in s (default: the task's, 0.08)",
    )
    parser.add_argument(
        "--counts",
        default="3",
        help="drum: strike counts to check, comma-separated (default 3, the paper's task)",
    )
    args = parser.parse_args()
    try:
        counts = [check_count(int(c)) for c in args.counts.split(",")]
    except ValueError as exc:  # CountError is one
        parser.error(f"--counts {args.counts!r}: {exc}")
    runs = [(t, n) for t in args.task for n in (counts if t == "drum" else [None])]
    for task_name, count in runs:
        options = {} if count is None else {"target_hits": count}
        env = task(task_name).make_env(camera=False, **options)
        if args.quiet_time is not None and task_name == "drum":
            env.unwrapped.counter.quiet_time = args.quiet_time
        driver = ExpertDriver()
        lengths, failed = [], []
        start = time.perf_counter()
        for seed in range(args.seeds):
            episode = Episode(env, driver, seed)
            result = episode.run()
            lengths.append(result.steps)
            hits = episode.info.get("hits")
            if count is not None and result.success and hits != count:
                failed.append(f"{seed} (success with {hits} hits)")
            elif not result.success:
                failed.append(f"{seed} ({result.failure or 'no success'})")
        wall = time.perf_counter() - start
        name = task_name if count is None else f"{task_name} N={count}"
        print(
            f"{name}: {args.seeds - len(failed)}/{args.seeds} seeds succeed; episode length "
            f"{np.mean(lengths):.1f} +- {np.std(lengths):.1f} steps (min {min(lengths)}, "
            f"max {max(lengths)}); {wall:.1f} s without camera"
            + (f"; failed seeds: {', '.join(failed)}" if failed else "")
        )
        env.close()


if __name__ == "__main__":
    main()
