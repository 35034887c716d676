"""Checkpoints are directories.

    <dir>/config.json        method, task, window, horizon, normaliser statistics, embedding
                             model, dataset fingerprint, training steps (+ the full config)
    <dir>/model.safetensors  the weights used for inference (the EMA weights after training)
    <dir>/train_log.jsonl    one JSON line per logged training step (written by training)

Loading checks each piece and says which is wrong: a missing directory or file, a corrupt
JSON or one missing a field, truncated weights, weights whose SHA-256 is not the one
config.json recorded at save (a flipped bit, another checkpoint's weights copied in), NaN or
infinite weights, weights that do not fit the config, or a checkpoint for another method or
task than the caller expects. Checkpoints saved before the hash was recorded load unchecked.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from policy.base import Policy
from policy.config import PolicyConfig
from policy.errors import CheckpointError, PolicyError

FORMAT = "diffcontrol-checkpoint/1"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
LOG_FILE = "train_log.jsonl"
# Fields every config.json must have (read by `load_checkpoint`).
REQUIRED_FIELDS = ("method", "task", "normalizer", "config")


def save_checkpoint(
    directory: str | Path,
    policy: Policy,
    training_steps: int = 0,
    dataset_fingerprint: str | None = None,
    half: bool = False,
    extra: dict[str, Any] | None = None,
    state_dict: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write `policy` (or `state_dict`, e.g. EMA weights) as a checkpoint directory.

    Files are written under temporary names and renamed, so an interrupted save leaves the
    previous checkpoint intact. `half` stores float16 weights (half the size; loading casts
    them back to float32). `extra` adds keys to config.json; the ones written here win.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = state_dict if state_dict is not None else policy.state_dict()
    tensors = {}
    for key, value in weights.items():
        value = value.detach().to("cpu").contiguous()
        if half and value.is_floating_point():
            value = value.half()
        tensors[key] = value
    cfg = policy.config
    meta = {
        "format": FORMAT,
        "method": cfg.method,
        "task": cfg.task,
        "window": cfg.window,
        "execution_horizon": cfg.execution_horizon,
        "embedding_model": cfg.embedding_model,
        "normalizer": policy.normalizer_stats(),
        "dataset_fingerprint": dataset_fingerprint,
        "training_steps": int(training_steps),
        "weights_dtype": "float16" if half else "float32",
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": cfg.to_dict(),
    }
    # `extra` adds to what the checkpoint says of itself and never overrides it, so a copy of
    # another checkpoint's config.json can be passed whole (scripts/halve_checkpoint.py).
    meta.update({k: v for k, v in (extra or {}).items() if k not in meta and k != "weights_sha256"})
    tmp_weights = directory / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp_weights))
    meta["weights_sha256"] = file_sha256(tmp_weights)
    tmp_config = directory / (CONFIG_FILE + ".tmp")
    tmp_config.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp_weights, directory / WEIGHTS_FILE)
    os.replace(tmp_config, directory / CONFIG_FILE)
    return directory


def save_derived_checkpoint(
    source: str | Path,
    out: str | Path,
    policy: Policy,
    extra: dict[str, Any],
    half: bool | None = None,
    record: str | None = None,
) -> Path:
    """Write `policy`, made from the checkpoint at `source`, as a checkpoint at `out` that keeps
    what the source says of itself (its config.json's keys, training steps, data fingerprint)
    with `extra` added, and a copy of its training log. For scripts that rewrite a trained
    checkpoint (scripts/halve_checkpoint.py, gate_transition.py, scale_transition.py).

    `half`: float16 weights (None: as the source's). `record`: a config key under which the
    source's path and weights digest are written (merged with `extra[record]`, if any)."""
    source, out = Path(source), Path(out)
    meta = read_checkpoint_config(source)
    if half is None:
        half = meta.get("weights_dtype") == "float16"
    if record is not None:
        origin = {"checkpoint": str(source), "weights_sha256": meta.get("weights_sha256")}
        extra = {**extra, record: {**origin, **extra.get(record, {})}}
    save_checkpoint(
        out,
        policy,
        training_steps=meta.get("training_steps", 0),
        dataset_fingerprint=meta.get("dataset_fingerprint"),
        half=half,
        extra={**meta, **extra},  # save_checkpoint writes its own keys (dtype, digest) anew
    )
    log = source / LOG_FILE
    if log.exists():
        (out / LOG_FILE).write_bytes(log.read_bytes())
    return out


def read_checkpoint_config(directory: str | Path) -> dict[str, Any]:
    """The checkpoint's config.json, validated; raises CheckpointError."""
    directory = Path(directory)
    if not directory.exists():
        raise CheckpointError(f"No checkpoint at {directory}.")
    if not directory.is_dir():
        raise CheckpointError(f"{directory} is a file; a checkpoint is a directory.")
    path = directory / CONFIG_FILE
    if not path.exists():
        raise CheckpointError(
            f"{directory} has no {CONFIG_FILE}; it is not a diffcontrol checkpoint."
        )
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path} is corrupt (not valid JSON: {exc}).") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a {FORMAT} config.")
    missing = [key for key in REQUIRED_FIELDS if key not in meta]
    if missing:
        raise CheckpointError(f"{path} has no {', '.join(repr(k) for k in missing)} field.")
    return meta


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_checkpoint(
    directory: str | Path,
    method: str | None = None,
    task: str | None = None,
    device: str | torch.device = "cpu",
) -> Policy:
    """Build the policy a checkpoint describes and load its weights (in eval mode).

    Args:
        method, task: if given, the checkpoint must be for them.
    """
    from policy.registry import build_policy

    directory = Path(directory)
    meta = read_checkpoint_config(directory)
    if method is not None and meta["method"] != method:
        raise CheckpointError(
            f"{directory} is a checkpoint of method {meta['method']!r}, not {method!r}."
        )
    if task is not None and meta["task"] != task:
        raise CheckpointError(
            f"{directory} is a checkpoint for task {meta['task']!r}, not {task!r}."
        )
    try:
        config = PolicyConfig.from_dict(meta["config"])
        policy = build_policy(config)
    except PolicyError as exc:
        raise CheckpointError(
            f"{directory}/{CONFIG_FILE} describes an invalid policy: {exc}"
        ) from exc
    weights_path = directory / WEIGHTS_FILE
    if not weights_path.exists():
        raise CheckpointError(f"{directory} has no {WEIGHTS_FILE}.")
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights_path} is truncated or corrupt ({exc}).") from exc
    expected = meta.get("weights_sha256")
    if expected is not None and file_sha256(weights_path) != expected:
        raise CheckpointError(
            f"{weights_path}: weights do not match {CONFIG_FILE}'s hash (the file was changed "
            "or comes from another checkpoint)."
        )
    tensors = {k: v.float() if v.is_floating_point() else v for k, v in tensors.items()}
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not v.isfinite().all()]
    if bad:
        raise CheckpointError(
            f"{weights_path}: weights contain NaN or infinite values (in {bad[0]}"
            f"{f' and {len(bad) - 1} more tensors' if len(bad) > 1 else ''})."
        )
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise CheckpointError(
            f"{weights_path} does not fit the policy in its config: {first}"
        ) from exc
    policy.load_normalizer_stats(meta["normalizer"])
    policy.checkpoint_meta = meta
    return policy.to(device).eval()
