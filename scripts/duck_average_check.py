"""Is the mean of two duck strategies a scoop? Replays the elementwise average of the left and
right demonstrations of the same scene, open loop, and counts how often it succeeds.

    python scripts/duck_average_check.py [--seeds 20] [--first 0] [--duck-approach over]

For each seed the duck expert is run twice on the same scene with the side forced (every
other draw is shared), then the average of the two action sequences (the shorter padded with
its last action) is replayed from the same reset. Each single strategy's actions replayed the
same way succeed (the simulation is deterministic), which the script checks too. A regression
policy that predicts the mean of the demonstrations at a scene does what the average does.
Prints one line per seed and a summary; the camera is off.
"""

from __future__ import annotations

import argparse

import numpy as np

import scenes
from app.episode import Episode, ExpertDriver, ReplayDriver
from scenes.experts import DUCK_APPROACHES, DuckExpert


def run(env, seed: int, policy=None, actions: np.ndarray | None = None):
    """One episode from reset(seed): closed loop with `policy` or open loop with `actions`
    (held at the last one). Returns (last info, the (T, 7) actions issued)."""
    issued = []
    driver = ExpertDriver(lambda _env: policy) if policy is not None else ReplayDriver(actions)
    episode = Episode(
        env, driver, seed, observer=lambda e: issued.append(e.action) if e.step else None
    )
    episode.run()
    return episode.info, np.array(issued)


def average_of_strategies(env, seed: int, approach: str = "side") -> dict:
    """Run left, right, and their average on scene `seed`; returns what happened."""
    out: dict = {"seed": seed}
    actions = {}
    for side in ("left", "right"):
        expert = DuckExpert(env, side, approach=approach)
        info, actions[side] = run(env, seed, policy=expert)
        out[side] = bool(info["success"])
        out[f"{side}_yaw"] = float(expert.yaw)  # the side's scoop yaw (its first attempt's)
        out[f"{side}_realised"] = expert.strategy
    steps = max(len(a) for a in actions.values())
    padded = [
        np.concatenate([a, np.repeat(a[-1:], steps - len(a), axis=0)]) for a in actions.values()
    ]
    info, _ = run(env, seed, actions=actions["left"])
    out["left_replayed"] = bool(info["success"])
    info, _ = run(env, seed, actions=0.5 * (padded[0] + padded[1]))
    out["average"] = bool(info["success"])
    out["average_failure"] = info["failure"]
    out["separation"] = abs(out["right_yaw"] - out["left_yaw"])  # rad between the two sides
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--duck-approach", choices=DUCK_APPROACHES, default="side", help="the expert's approach"
    )
    args = parser.parse_args()
    env = scenes.make("duck", camera=False)
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        row = average_of_strategies(env, seed, args.duck_approach)
        rows.append(row)
        print(
            f"seed {seed}: left {row['left']}, right {row['right']}, left replayed "
            f"{row['left_replayed']}, average {row['average']} ({row['average_failure'] or 'scooped'}); "
            f"sides {row['separation']:.2f} rad apart"
            + ("" if row["left_realised"] != row["right_realised"] else ", one side only (a wall)")
        )
    env.close()
    both = [r for r in rows if r["left_realised"] != r["right_realised"]]
    wide = [r for r in both if r["separation"] >= 2.3]
    print(
        f"average of the two strategies scoops on {sum(r['average'] for r in rows)}/{len(rows)} "
        f"scenes; {sum(r['average'] for r in both)}/{len(both)} where both sides fit, "
        f"{sum(r['average'] for r in wide)}/{len(wide)} where they are >= 2.3 rad apart; "
        f"single strategies {sum(r['left'] and r['right'] for r in rows)}/{len(rows)}"
    )


if __name__ == "__main__":
    main()
