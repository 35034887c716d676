"""Where the shipped checkpoints live and which methods a task can run.

Checkpoints are looked up as `<assets>/checkpoints/<task>/<method>/`, where `<assets>` is the
repository's `assets/` folder or the directory named by $DIFFCONTROL_ASSETS.
"""

from __future__ import annotations

import os
from pathlib import Path

from policy.config import METHODS

REPO_ASSETS = Path(__file__).resolve().parent.parent / "assets"


def assets_dir() -> Path:
    return Path(os.environ.get("DIFFCONTROL_ASSETS", REPO_ASSETS))


#: BID has no checkpoint of its own: it decodes the task's Diffusion Policy, and the weak model
#: of its forward contrast is an earlier checkpoint of that training run, in `<that dir>/early/`
#: (without one, forward contrast is off: backward coherence alone).
CHECKPOINT_OF = {"bid": "diffusion_policy"}
BID_WEAK_DIR = "early"


def checkpoint_dir(task: str, method: str) -> Path:
    return assets_dir() / "checkpoints" / task / CHECKPOINT_OF.get(method, method)


def available_methods(task: str) -> dict[str, str | None]:
    """method -> None if its checkpoint for `task` loads, else the reason it cannot run."""
    from policy.checkpoint import read_checkpoint_config
    from policy.errors import CheckpointError

    out: dict[str, str | None] = {}
    for method in METHODS:
        path = checkpoint_dir(task, method)
        if not path.exists():
            out[method] = f"no checkpoint for {task} (expected {path})"
            continue
        try:
            meta = read_checkpoint_config(path)
        except CheckpointError as exc:
            out[method] = str(exc)
            continue
        if meta["method"] != CHECKPOINT_OF.get(method, method) or meta["task"] != task:
            out[method] = f"{path} holds {meta['method']} for {meta['task']}"
            continue
        out[method] = None
    return out


def load_executor(
    task: str,
    method: str,
    device: str = "cpu",
    checkpoint: str | Path | None = None,
    seed: int | None = None,
    fast: bool = False,
):
    """A `policy.runner.WindowExecutor` for the shipped (or given) checkpoint; `fast` samples
    with `policy.fast.make_fast` (the same windows up to float rounding, see docs/bench.md).

    Raises policy.errors.CheckpointError with the reason when it cannot be loaded.
    """
    from policy.runner import WindowExecutor

    policy = load_policy(task, method, device=device, checkpoint=checkpoint)
    return WindowExecutor(policy, device=device, seed=seed, fast=fast)


def load_policy(task: str, method: str, device: str = "cpu", checkpoint: str | Path | None = None):
    """The policy of the shipped (or given) checkpoint; for `bid`, BID around the Diffusion
    Policy checkpoint, with forward contrast against its `early/` if that is there.

    Raises policy.errors.CheckpointError with the reason when it cannot be loaded.
    """
    from policy.checkpoint import load_checkpoint

    path = Path(checkpoint) if checkpoint is not None else checkpoint_dir(task, method)
    if method != "bid":
        return load_checkpoint(path, method=method, task=task, device=device)
    from policy.bid import BidOptions, load_bid

    weak = path / BID_WEAK_DIR
    weak = weak if weak.exists() else None
    options = BidOptions(forward_contrast=weak is not None)
    return load_bid(path, weak, options, task=task, device=device)
