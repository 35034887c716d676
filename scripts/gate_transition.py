"""Write a copy of a trained Diff-Control that uses its transition model only where the camera
is blocked (`transition_when="blocked"`, docs/baselines.md), as `train --transition-when
blocked` would have built it.

    python scripts/gate_transition.py runs/duck/w24clear_dc runs/duck/w24clear_dc_gated \
        --data data/duck.zarr

The weights are the source's, unchanged. What is added: the option in the config, and the
blocked view the policy compares its frames with (the mean of up to 32 recorded blocked frames
of `--data`, taken evenly over its `data/occluded` rows, as the blocked-view swap takes them).
The config records where that view came from under `blocked_view`; the training log is
copied beside it. It prints how far the dataset's blocked and clear frames lie from the view.
Loading the copy gives a policy that samples exactly what the source does whenever its frame
is the blocked view, and exactly what the source's base does otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def recorded_blocked_frames(data: Path):
    """(K, 3, H, H) float in [0, 1]: up to `BANK_SIZE` blocked frames of the dataset, evenly
    spread over its `data/occluded` rows (`policy.augment.blocked_frames`)."""
    from policy.augment import BANK_SIZE, blocked_frames, evenly_spread
    from scenes.dataset import DatasetError, open_dataset

    group = open_dataset(data)
    if "data/occluded" not in group:
        raise DatasetError(f"{data} records no blocked frames (no data/occluded).")
    # only these rows' images are read, not the whole dataset's
    rows = evenly_spread(group["data/occluded"][:], BANK_SIZE)
    if len(rows) == 0:
        raise DatasetError(f"{data} has no blocked frames: collect it with --occlusion-fraction.")
    image = np.asarray(group["data/image"].get_orthogonal_selection((rows,)))
    return blocked_frames(image, np.ones(len(image), bool))


def separation(policy, data: Path, rows: int = 256) -> tuple[float, float]:
    """How far from the policy's blocked view the dataset's frames lie (mean absolute pixel
    difference in [0, 1]): the largest over up to `rows` blocked frames and the smallest over
    up to `rows` clear ones, each taken evenly over the dataset (NaN where there are none)."""
    import torch

    from policy.augment import evenly_spread
    from scenes.dataset import open_dataset

    group = open_dataset(data)
    occluded = np.asarray(group["data/occluded"][:]).astype(bool)

    def distances(pick: np.ndarray) -> torch.Tensor:
        image = np.asarray(group["data/image"].get_orthogonal_selection((pick,)))
        frames = torch.from_numpy(image).permute(0, 3, 1, 2).float() / 255.0
        return (frames - policy.blocked_view.float()).abs().mean(dim=(1, 2, 3))

    blocked, clear = evenly_spread(occluded, rows), evenly_spread(~occluded, rows)
    farthest = float(distances(blocked).max()) if len(blocked) else float("nan")
    nearest = float(distances(clear).min()) if len(clear) else float("nan")
    return farthest, nearest


def gate(source: Path, out: Path, data: Path, distance: float | None = None):
    """Write the gated copy of `source` to `out`; returns the gated policy."""
    from policy.checkpoint import load_checkpoint, save_derived_checkpoint

    trained = load_checkpoint(source, method="diff_control")
    policy = trained.with_transition_when("blocked", blocked_distance=distance)
    frames = recorded_blocked_frames(data)
    policy.set_blocked_view(frames)
    extra = {"blocked_view": {"frames": len(frames), "from": str(data)}}
    save_derived_checkpoint(source, out, policy, extra, record="gated_from")
    return policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("source", type=Path, help="a Diff-Control checkpoint directory")
    p.add_argument("out", type=Path, help="where to write the gated copy (not the source)")
    p.add_argument(
        "--data", type=Path, required=True, help="a dataset with recorded blocked frames"
    )
    p.add_argument(
        "--blocked-distance",
        type=float,
        help="mean absolute pixel difference in [0, 1] below which a frame is the blocked "
        "view (default: the option's, 0.1)",
    )
    args = p.parse_args(argv)
    from policy.errors import PolicyError
    from scenes.dataset import DatasetError

    if args.out.resolve() == args.source.resolve():
        p.error("write the copy elsewhere: OUT is the source")
    try:
        policy = gate(args.source, args.out, args.data, args.blocked_distance)
    except (PolicyError, DatasetError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    farthest, nearest = separation(policy, args.data)
    print(f"wrote {args.out} (the transition model of {args.source} only where blocked)")
    print(
        f"{args.data}: blocked frames within {farthest:.3f} of the blocked view, clear frames "
        f"{nearest:.3f} or more away; a frame counts as blocked below "
        f"{policy.options.blocked_distance:g}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
