"""Write a copy of a trained Diff-Control whose transition model pushes S times as hard: every
residual it adds to the base (the zero convolutions' outputs, skips and middle block) is
multiplied by S, as diffusers' `controlnet_conditioning_scale` does for an image ControlNet.

    python scripts/scale_transition.py assets/checkpoints/duck/diff_control /tmp/dc_s1.5 --scale 1.5
    diffcontrol eval --task duck --method diff_control --checkpoint /tmp/dc_s1.5 --occlude \
        --trials 75 --seed 500 --fast --json

The zero convolutions are the last, linear layer of each path from the transition model into
the base, so scaling their weights and biases by S scales exactly what the base receives, on
the eager and the fast paths alike; nothing else changes (S = 1 is the source, S = 0 its base
alone). The config records the scale and the source under `transition_scaled`. An experiment:
does the trained transition model carry too little of the previous window (S > 1 helps) or
too much (S < 1)? docs/evaluation.md has what it gave on the duck.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: the transition model's output layers (`policy.controlnet.ControlNet1D`)
ZERO_PREFIXES = ("transition.zero_skips.", "transition.zero_mid.")


def scale_transition(policy, scale: float) -> int:
    """Multiply the transition model's zero convolutions by `scale` in place; returns how many
    weights were scaled."""
    import torch

    from policy.errors import ConfigError

    if not math.isfinite(scale) or scale < 0:
        raise ConfigError(f"The scale should be a finite number, 0 or more. Got {scale}.")
    if not hasattr(policy, "transition"):
        raise ConfigError("Only a Diff-Control has a transition model to scale.")
    scaled = 0
    with torch.no_grad():
        for name, param in policy.named_parameters():
            if name.startswith(ZERO_PREFIXES):
                param.mul_(scale)
                scaled += param.numel()
    if scaled == 0:
        raise ConfigError("This Diff-Control's transition model has no zero convolutions.")
    return scaled


def write_scaled(source: Path, out: Path, scale: float):
    """Write the scaled copy of `source` to `out`; returns the scaled policy."""
    from policy.checkpoint import load_checkpoint, save_derived_checkpoint

    policy = load_checkpoint(source, method="diff_control")
    scale_transition(policy, scale)
    extra = {"transition_scaled": {"scale": scale}}
    save_derived_checkpoint(source, out, policy, extra, record="transition_scaled")
    return policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("source", type=Path, help="a Diff-Control checkpoint directory")
    p.add_argument("out", type=Path, help="where to write the scaled copy (not the source)")
    p.add_argument(
        "--scale", type=float, required=True, help="S: 1 keeps the source, 0 leaves its base"
    )
    args = p.parse_args(argv)
    from policy.errors import PolicyError

    if args.out.resolve() == args.source.resolve():
        p.error("write the copy elsewhere: OUT is the source")
    try:
        write_scaled(args.source, args.out, args.scale)
    except (PolicyError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} (the transition model of {args.source} scaled by {args.scale:g})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
