"""How much of the drum's count a one-window memory can carry, read from the demonstrations.

Diff-Control conditions each new window on the previous one: at control step t it plans
[t, t + W) given the window planned h steps earlier, [t - h, t - h + W), and the instruction.
Whatever that previous window does not show has to be guessed. This script asks, of the
expert's own demonstrations, how often the previous window and the instruction leave the
number of strikes still to come undecided, for a window length W and horizon h:

- each step of an episode is read as a phase from the commanded stick height: approach
  (above the hover pose), hover, or strike (below it); a strike starts where the stick first
  goes below the hover;
- a decision at step t (t = h, 2h, ...) has the key (instruction count, what the previous
  window shows: its runs of one phase, up to the expert's random timing, `shape`) and the
  answer "strikes that start after the previous window ends";
- a key seen with more than one answer is ambiguous: no policy that sees only the key can be
  right every time. The best it can do is the answer most often seen with that key.
- an episode is "decidable" when every one of its decisions has the most common answer of
  its key: an upper bound, in these demonstrations, on what a one-window memory can count.

The stateless row (key: count and the current phase only) is what a policy without the
previous window sees. The windows the policy runs on are its own in closed loop, not the
expert's, so these are bounds on the information, not predictions of success rates.

    python scripts/drum_memory.py --data data/drum_counts.zarr --windows 16 32
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

APPROACH, HOVER, STRIKE = 0, 1, 2


def phases(z: np.ndarray, tol: float = 0.002) -> np.ndarray:
    """Per step phase of one episode's commanded heights: the hover is where it ends."""
    hover = float(z[-1])
    out = np.full(len(z), HOVER, dtype=np.int8)
    out[z > hover + tol] = APPROACH
    out[z < hover - tol] = STRIKE
    return out


def onsets(phase: np.ndarray) -> np.ndarray:
    """Steps where a strike starts."""
    strike = phase == STRIKE
    return np.flatnonzero(strike & ~np.concatenate([[False], strike[:-1]]))


def decisions(phase: np.ndarray, count: int, window: int, horizon: int, stateless: bool):
    """(key, answer) of every decision of one episode (the phase padded with its last value)."""
    starts = onsets(phase)
    end = len(phase)
    padded = np.concatenate([phase, np.full(window, phase[-1], dtype=np.int8)])
    for t in range(horizon, end, horizon):
        prev_start = t - horizon
        seen_until = prev_start + window
        answer = int((starts >= seen_until).sum())
        if stateless:
            key = (count, int(padded[t]))
        else:
            key = (count, shape(padded[prev_start:seen_until]))
        yield key, answer


def shape(window: np.ndarray) -> tuple:
    """What a window shows, up to the expert's random timing: its runs of one phase, each with
    a length class. Hover runs of 1-2 steps are the pause between strikes, 3 or more the wait
    before the first strike or the rest after the last; a short run that touches the window's
    edge could be either. Strikes are 3-step V's (a cut one at an edge is its own class);
    approach runs are one class whatever their length. Exact lengths are not part of the key:
    they are the expert's random gaps, which say nothing about the count."""
    runs, start = [], 0
    for i in range(1, len(window) + 1):
        if i == len(window) or window[i] != window[start]:
            phase, length = int(window[start]), i - start
            edge = start == 0 or i == len(window)
            if phase == HOVER:
                cls = "long" if length >= 3 else ("edge" if edge else "short")
            elif phase == STRIKE:
                cls = "cut" if edge and length < 3 else "full"
            else:
                cls = "any"
            runs.append((phase, cls))
            start = i
    return tuple(runs)


def analyse(episodes, window: int, horizon: int, stateless: bool = False) -> dict:
    """Per count: decisions, ambiguous share, best accuracy, decidable episodes."""
    answers: dict = defaultdict(Counter)
    per_episode = []
    for phase, count in episodes:
        rows = list(decisions(phase, count, window, horizon, stateless))
        per_episode.append((count, rows))
        for key, answer in rows:
            answers[key][answer] += 1
    best = {key: c.most_common(1)[0][0] for key, c in answers.items()}
    table: dict = {}
    for count, rows in per_episode:
        t = table.setdefault(
            count, {"episodes": 0, "decidable": 0, "decisions": 0, "ambiguous": 0, "right": 0}
        )
        t["episodes"] += 1
        t["decisions"] += len(rows)
        t["ambiguous"] += sum(len(answers[k]) > 1 for k, _ in rows)
        right = [best[k] == a for k, a in rows]
        t["right"] += sum(right)
        t["decidable"] += all(right)
    return table


def load_episodes(path: Path):
    import zarr

    try:
        root = zarr.open(str(path), mode="r")
        ends = root["meta/episode_ends"][:]
        counts = root["meta/target_hits"][:]
        z = root["data/action"][:, 2]
    except (KeyError, FileNotFoundError, ValueError) as exc:
        raise SystemExit(
            f"{path}: not a drum dataset with meta/target_hits ({exc}). Collect one with "
            "`diffcontrol collect --task drum --counts 1,2,3,4,5 --episodes 300 --out "
            "data/drum_counts.zarr`."
        ) from None
    starts = np.concatenate([[0], ends[:-1]])
    return [(phases(z[a:b]), int(n)) for a, b, n in zip(starts, ends, counts, strict=True)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/drum_counts.zarr"))
    p.add_argument("--windows", type=int, nargs="+", default=[16, 32], help="window lengths W")
    p.add_argument("--horizon", type=int, default=8, help="execution horizon h")
    args = p.parse_args(argv)
    if not args.data.exists():
        print(f"No dataset at {args.data}.", file=sys.stderr)
        return 2
    for w in args.windows:
        if not 1 <= args.horizon <= w:
            print(f"The horizon should be between 1 and the window ({w}).", file=sys.stderr)
            return 2
    episodes = load_episodes(args.data)
    print(f"{len(episodes)} episodes from {args.data}, h = {args.horizon}")
    rows = [("stateless", analyse(episodes, args.windows[0], args.horizon, stateless=True))]
    rows += [(f"W = {w}", analyse(episodes, w, args.horizon)) for w in args.windows]
    counts = sorted(rows[0][1])
    print("memory     | " + " | ".join(f"N = {n}: ambiguous, best acc, decidable" for n in counts))
    for name, table in rows:
        cells = []
        for n in counts:
            t = table[n]
            cells.append(
                f"{100 * t['ambiguous'] / t['decisions']:4.0f} % {100 * t['right'] / t['decisions']:4.0f} %"
                f" {t['decidable']:3d}/{t['episodes']}"
            )
        print(f"{name:10s} | " + " | ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
