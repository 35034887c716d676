"""Where the shipped checkpoints live and which methods a task can run.

Checkpoints are looked up as `<assets>/checkpoints/<task>/<folder>/`, where `<assets>` is the
repository's `assets/` folder or the directory named by $DIFFCONTROL_ASSETS and `<folder>` is
the method's `policy.registry.MethodSpec.checkpoint_method` (its own name, except for a method
that reads another's checkpoint: BID decodes the task's Diffusion Policy). How a method loads
is its own (`MethodSpec.load`); nothing here names a method.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ASSETS = Path(__file__).resolve().parent.parent / "assets"


def assets_dir() -> Path:
    return Path(os.environ.get("DIFFCONTROL_ASSETS", REPO_ASSETS))


def checkpoint_dir(task: str, method: str) -> Path:
    from policy.registry import method_spec

    return assets_dir() / "checkpoints" / task / method_spec(method).checkpoint_method


def available_methods(task: str) -> dict[str, str | None]:
    """method -> None if its checkpoint for `task` loads, else the reason it cannot run."""
    from policy import registry
    from policy.checkpoint import read_checkpoint_config
    from policy.errors import CheckpointError

    out: dict[str, str | None] = {}
    for method, spec in registry.SPECS.items():
        path = checkpoint_dir(task, method)
        if not path.exists():
            out[method] = f"no checkpoint for {task} (expected {path})"
            continue
        try:
            meta = read_checkpoint_config(path)
        except CheckpointError as exc:
            out[method] = str(exc)
            continue
        if meta["method"] != spec.checkpoint_method or meta["task"] != task:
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
    replan_every: int | None = None,
    history: bool = True,
):
    """A `policy.runner.WindowExecutor` for the shipped (or given) checkpoint; `fast` samples
    with `policy.fast.make_fast` (the same windows up to float rounding, see docs/bench.md);
    `replan_every` k executes k actions per window (default: the checkpoint's h); `history`
    False never conditions a window on the previous one.

    Raises policy.errors.CheckpointError with the reason when it cannot be loaded.
    """
    from policy.runner import WindowExecutor

    policy = load_policy(task, method, device=device, checkpoint=checkpoint)
    return WindowExecutor(
        policy, device=device, seed=seed, fast=fast, replan_every=replan_every, history=history
    )


def load_policy(task: str, method: str, device: str = "cpu", checkpoint: str | Path | None = None):
    """The policy of the shipped (or given) checkpoint, loaded the method's own way
    (`policy.registry.MethodSpec.load`: for `bid`, BID around the Diffusion Policy checkpoint,
    with forward contrast against its `early/` if that is there).

    Raises policy.errors.CheckpointError with the reason when it cannot be loaded.
    """
    from policy.registry import method_spec

    path = Path(checkpoint) if checkpoint is not None else checkpoint_dir(task, method)
    return method_spec(method).load(path, task=task, device=device)
