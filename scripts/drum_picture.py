"""What the demo's drum overlay shows, counted over closed-loop runs.

    python scripts/drum_picture.py [--episodes 5] [--samples 8] [--run diff_control] [--json]

Runs the drum as `diffcontrol demo --task drum` does with Compare on: one policy (`--run`)
drives the arm through an `app.episode.Episode`, sampling `--samples` windows at every replan
and executing the first; the other policy samples as many from the same observation (and
previous window). A window "strikes" if its z goes below 4 cm above the drum head (the hover pose is
7.4-10.4 cm above it). Replans are grouped by the hits counted so far; for each group the
script prints how many replans there were, the mean share of each method's windows that strike
and how many replans were "split" (between a quarter and three quarters of the windows strike:
both z-modes on screen at once). Uses the shipped checkpoints; episode seeds 10000 onwards.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from app.catalogue import PROTOCOL

STRIKE_ABOVE_HEAD = 0.04  # m
METHODS = ("diff_control", "diffusion_policy")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--samples", type=int, default=8)
    parser.add_argument("--run", default="diff_control", choices=METHODS)
    parser.add_argument(
        "--seed",
        type=int,
        default=PROTOCOL.seed_offset,
        help=f"first episode seed (default {PROTOCOL.seed_offset}, evaluation's first)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    args = parser.parse_args()
    if args.episodes < 1 or args.samples < 2:
        parser.error("--episodes must be >= 1 and --samples >= 2")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import scenes
    from app.checkpoints import load_executor
    from app.episode import Episode, PolicyDriver, SamplerSettings
    from policy.errors import CheckpointError
    from policy.language import get_text_encoder

    try:
        executors = {m: load_executor("drum", m, seed=args.seed) for m in METHODS}
    except CheckpointError as exc:
        print(f"drum_picture: {exc}", file=sys.stderr)
        return 2
    encoder = get_text_encoder()
    env = scenes.make("drum")
    runner = executors[args.run]
    other = next(m for m in METHODS if m != args.run)
    rows: list[dict] = []
    last_info: dict = {}

    def record(event) -> None:
        # The running policy's windows are the ones it sampled for this replan (the first is
        # executed); the other's come from the same observation and previous window. The
        # replan was made from the previous step's observation, so its hits are that step's.
        info, last_info["info"] = last_info.get("info", event.info), event.info
        if not event.replanned:
            return
        plan = event.plan
        head = float(env.unwrapped.drum_pos[2])
        windows = {
            args.run: plan.samples,
            other: executors[other].sample(
                plan.observation, num_samples=args.samples, prev_window=plan.prev_window
            ),
        }
        row = {"hits": int(info.get("hits", 0))}
        for method, samples in windows.items():
            row[method] = float(np.mean(samples[:, :, 2].min(axis=1) < head + STRIKE_ABOVE_HEAD))
        rows.append(row)

    outcomes = []
    for episode in range(args.episodes):
        seed = args.seed + episode
        executors[other].reset(seed=seed)
        last_info.clear()
        driver = PolicyDriver(runner, SamplerSettings(num_samples=args.samples))
        result = Episode(env, driver, seed, encoder=encoder, observer=record).run()
        outcomes.append({"seed": seed, "success": result.success, **result.progress})
    env.close()

    groups = {}
    for label, keep in (
        ("0 hits", lambda h: h == 0),
        ("1-2 hits", lambda h: h in (1, 2)),
        ("3+ hits", lambda h: h >= 3),
    ):
        chosen = [r for r in rows if keep(r["hits"])]
        groups[label] = {"replans": len(chosen)}
        for method in METHODS:
            shares = np.array([r[method] for r in chosen])
            groups[label][method] = {
                "strike_share": round(float(shares.mean()), 3) if len(chosen) else None,
                "split_replans": int(np.sum((shares >= 0.25) & (shares <= 0.75))),
            }
    print(f"drum, {args.run} driving, {args.samples} windows per method per replan")
    print(f"{'hits so far':<12}{'replans':>8}  strike share (split replans)")
    for label, g in groups.items():
        cells = "  ".join(f"{m}: {g[m]['strike_share']} ({g[m]['split_replans']})" for m in METHODS)
        print(f"{label:<12}{g['replans']:>8}  {cells}")
    print("episodes:", ", ".join(f"{o['seed']}: {o['hits']} hits" for o in outcomes))
    if args.json:
        print(json.dumps({"settings": vars(args), "groups": groups, "episodes": outcomes}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
