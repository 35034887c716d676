"""Paired comparison of two evaluations run on the same episode seeds.

    diffcontrol eval --task duck --method diff_control --occlude --json > a.json
    diffcontrol eval --task duck --method diffusion_policy --occlude --json > b.json
    python scripts/paired.py a.json b.json

    python scripts/paired.py docs/results/results.json:diff_control/duck_occluded \\
        docs/results/results.json:diffusion_policy/duck_occluded

Two policies evaluated on the same seeds meet the same scenes, so what separates them is the
seeds on which exactly one succeeded. The script prints the four counts (both, only A, only B,
neither) and the exact two-sided McNemar test on the discordant seeds (a binomial test with
p = 1/2: under "the two policies are equally good" each discordant seed is a coin flip).

Each argument is the JSON that `diffcontrol eval --json` prints (its last line is read, so a log
with the JSON at the end works too), or `results.json:METHOD/EXPERIMENT` from
`diffcontrol reproduce`. Both must hold the per-trial `successes` and `seeds`
(`app.rollout.summarize`; evaluations written before that key existed cannot be paired).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


class PairingError(ValueError):
    """An evaluation that cannot be read or paired (the message says why)."""


def load_trials(spec: str) -> dict[int, bool]:
    """seed -> success of one evaluation named by `spec` (a file, or FILE:METHOD/EXPERIMENT)."""
    path, _, key = spec.partition(":")
    if not Path(path).is_file():
        raise PairingError(f"{path}: no such file")
    text = Path(path).read_text().strip()
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        lines = text.splitlines()
        try:
            data = json.loads(lines[-1]) if lines else None
        except json.JSONDecodeError:
            data = None
        if data is None:
            raise PairingError(f"{path}: neither the file nor its last line is JSON") from None
    if key:
        method, _, experiment = key.partition("/")
        try:
            data = data["results"][method][experiment]
        except (KeyError, TypeError):
            raise PairingError(f"{path}: no results[{method!r}][{experiment!r}]") from None
    if isinstance(data, dict) and isinstance(data.get("metrics"), dict):
        data = data["metrics"]  # `diffcontrol eval --json` wraps the metrics
    if not isinstance(data, dict) or "successes" not in data or "seeds" not in data:
        raise PairingError(
            f"{spec}: no per-trial 'successes' and 'seeds' (an evaluation written before "
            "app.rollout.summarize recorded them, or not an evaluation)"
        )
    seeds, successes = data["seeds"], data["successes"]
    if len(seeds) != len(successes):
        raise PairingError(f"{spec}: {len(seeds)} seeds but {len(successes)} successes")
    return {int(s): bool(ok) for s, ok in zip(seeds, successes, strict=True)}


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: binomial(only_a + only_b, 1/2), both tails."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def compare(a: dict[int, bool], b: dict[int, bool]) -> dict:
    """The paired counts over the seeds both evaluations ran, and McNemar's p."""
    if set(a) != set(b):
        raise PairingError(
            f"the evaluations ran different seeds ({len(set(a) - set(b))} only in the first, "
            f"{len(set(b) - set(a))} only in the second): not paired"
        )
    both = sum(a[s] and b[s] for s in a)
    only_a = sum(a[s] and not b[s] for s in a)
    only_b = sum(b[s] and not a[s] for s in a)
    return {
        "trials": len(a),
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "neither": len(a) - both - only_a - only_b,
        "rate_a": sum(a.values()) / len(a),
        "rate_b": sum(b.values()) / len(b),
        "mcnemar_p": mcnemar_exact(only_a, only_b),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Paired comparison (McNemar) of two evaluations on the same seeds.",
        epilog="Each evaluation: the output of `diffcontrol eval --json`, or "
        "results.json:METHOD/EXPERIMENT from `diffcontrol reproduce`.",
    )
    p.add_argument("a", help="the first evaluation")
    p.add_argument("b", help="the second evaluation")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    args = p.parse_args(argv)
    try:
        r = compare(load_trials(args.a), load_trials(args.b))
    except PairingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r))
        return 0
    print(
        f"A: {args.a}: {r['rate_a']:.0%}   B: {args.b}: {r['rate_b']:.0%}   ({r['trials']} seeds)"
    )
    print(
        f"both {r['both']}, only A {r['only_a']}, only B {r['only_b']}, neither {r['neither']}; "
        f"exact McNemar p = {r['mcnemar_p']:.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
