"""Write a checkpoint again with float16 weights (half the size), as `train --half` would have.

    python scripts/halve_checkpoint.py runs/w24/dp assets/checkpoints/drum/diffusion_policy

For a run trained without `--half` whose weights are to be shipped (the repository keeps each
weights file under 10 MB). The weights are rounded to float16 and nothing else changes: the
config (training steps, data fingerprint, how it was trained) is carried over, with
`weights_dtype` and `weights_sha256` written anew and `halved_from` recording the source; the
training log is copied beside it. Loading casts the weights back to float32, so the halved
checkpoint samples what the source does up to float16 rounding. A Diff-Control trained on the
source as its `--base` with `--half` holds exactly these rounded base weights.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def halve(source: Path, out: Path) -> Path:
    from policy.checkpoint import load_checkpoint, read_checkpoint_config, save_derived_checkpoint

    meta = read_checkpoint_config(source)
    extra = {}
    if isinstance(meta.get("train_config"), dict):
        extra["train_config"] = {**meta["train_config"], "half_weights": True}
    policy = load_checkpoint(source)
    return save_derived_checkpoint(source, out, policy, extra, half=True, record="halved_from")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("source", type=Path, help="a checkpoint directory")
    p.add_argument("out", type=Path, help="where to write the float16 copy (not the source)")
    args = p.parse_args(argv)
    from policy.errors import PolicyError

    if args.out.resolve() == args.source.resolve():
        p.error("write the copy elsewhere: OUT is the source")
    try:
        halve(args.source, args.out)
    except (PolicyError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} (float16 weights of {args.source})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
