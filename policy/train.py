"""Training any method: AdamW, warm-up + cosine learning rate, EMA, checkpoints, resume.

One loop serves all five methods: it optimises `policy.trainable_parameters()` (for
Diff-Control's stage two, only the transition model) on `policy(batch)`, the method's loss.
Every `checkpoint_every` steps it writes the inference checkpoint (EMA weights) and a
`training_state.pt` beside it with everything needed to resume: raw weights, optimiser, LR
schedule, EMA and step. Rerunning the same command after an interruption continues from there;
a resume with another dataset or another optimisation setting is refused (the state file
records both), and so is an output directory that holds anything but this run's files, unless
`overwrite` says to start over.

Under `torchrun` (several processes) the policy is wrapped in DistributedDataParallel (gloo on
the CPU, NCCL on a GPU), each process takes its share of every epoch, and process 0 alone
writes checkpoints and logs.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from tqdm.auto import tqdm

from policy.base import Policy
from policy.checkpoint import CONFIG_FILE, LOG_FILE, WEIGHTS_FILE, save_checkpoint
from policy.config import PolicyConfig
from policy.dataset import WindowDataset
from policy.errors import CheckpointError, ConfigError, PolicyError

STATE_FILE = "training_state.pt"
# What training writes into its output directory; anything else there is someone else's.
# ("base" is Diff-Control's stage one, trained into OUT/base before stage two into OUT.)
OWN_FILES = (STATE_FILE, LOG_FILE, CONFIG_FILE, WEIGHTS_FILE)
OWN_ENTRIES = {"base", LOG_FILE, *(name + ".tmp" for name in OWN_FILES)}
# TrainConfig fields a resumed run must share with the run it continues; the others (how
# often to log and checkpoint, how the weights are stored) do not change the result.
RESUME_FIELDS = (
    "steps",
    "batch_size",
    "lr",
    "weight_decay",
    "warmup_steps",
    "ema_power",
    "grad_clip",
    "seed",
)


@dataclass
class TrainConfig:
    """Optimisation settings.

    Attributes:
        steps: optimiser steps in total (a resumed run stops at the same total).
        batch_size: windows per step and process.
        lr: peak AdamW learning rate (the original Diff-Control used 1e-4).
        weight_decay: AdamW weight decay (original: 1e-6).
        warmup_steps: linear warm-up before the cosine decay.
        ema_power: EMA warm-up power (original: 0.75); 0 disables EMA.
        grad_clip: max gradient norm, or 0 for none.
        checkpoint_every: steps between checkpoints (and at the end).
        log_every: steps between lines of train_log.jsonl.
        seed: seeds initial noise, batch order and diffusion noise.
        half_weights: store the inference checkpoint in float16.
        keep_steps: steps whose inference checkpoint is also kept, in `<out>/step_<N>/`
            (for example BID's weak model, an earlier checkpoint of the same run).
    """

    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_power: float = 0.75
    grad_clip: float = 1.0
    checkpoint_every: int = 500
    log_every: int = 25
    seed: int = 0
    half_weights: bool = False
    keep_steps: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ConfigError(
                    f"`{name}` should be at least 1. Got {name}={getattr(self, name)}."
                )
        if self.lr <= 0:
            raise ConfigError(f"`lr` should be positive. Got lr={self.lr}.")
        for keep in self.keep_steps:
            if not 1 <= keep <= self.steps:
                raise ConfigError(
                    f"A kept step should be between 1 and steps={self.steps}. Got {keep}."
                )


def seed_everything(seed: int) -> None:
    """Seed torch's global generator; call it before building a policy, so that its initial
    weights, and so the whole run, follow from the seed."""
    torch.manual_seed(seed)


def prepare_out_dir(out_dir: Path, overwrite: bool = False) -> None:
    """Refuse an output directory that is not this run's; with `overwrite`, start over.

    A directory is this run's if it is empty or missing, holds a resume file, or holds only
    what an interrupted run leaves before its first checkpoint (the log, temporary files,
    Diff-Control's base/).
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is a file; a checkpoint is a directory.")
    if overwrite:
        for name in OWN_FILES:
            (out_dir / name).unlink(missing_ok=True)
        return
    if not out_dir.is_dir() or (out_dir / STATE_FILE).exists():
        return
    foreign = sorted(p.name for p in out_dir.iterdir() if p.name not in OWN_ENTRIES)
    if foreign:
        shown = ", ".join(foreign[:3]) + (
            f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        )
        raise ConfigError(
            f"--out {out_dir} already holds {shown} but no {STATE_FILE}, so it is not a run "
            "to resume; choose an empty directory or pass --overwrite to replace its checkpoint."
        )


def resolve_device(name: str) -> torch.device:
    """'cpu', 'cuda' or 'cuda:N', checked against what this machine has."""
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(
            f"--device {name} was asked for but this machine has no CUDA GPU (use --device cpu)."
        )
    if name != "cpu" and not name.startswith("cuda"):
        raise ConfigError(f"Unknown device {name!r}; use cpu or cuda.")
    return torch.device(name)


def distributed_context(device: torch.device) -> tuple[int, int]:
    """(rank, world_size); initialises the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), world


def train(
    policy: Policy,
    dataset: WindowDataset,
    config: TrainConfig,
    out_dir: str | Path,
    device: str | torch.device = "cpu",
    progress: bool = True,
    extra_meta: dict | None = None,
    overwrite: bool = False,
) -> dict:
    """Train `policy` in place; resumes from `out_dir/training_state.pt` if it exists.

    `out_dir` must be empty, missing or this run's (see `prepare_out_dir`); `overwrite`
    deletes its checkpoint, log and resume file first and trains from the start.

    Returns a summary: final step, last logged loss, seconds spent in this call.
    """
    out_dir = Path(out_dir)
    device = torch.device(device)
    rank, world = distributed_context(device)
    if rank == 0:
        prepare_out_dir(out_dir, overwrite)
    if world > 1:
        torch.distributed.barrier()
    torch.manual_seed(config.seed + rank)
    policy.to(device).train()
    params = list(policy.trainable_parameters())
    if not params:
        raise ConfigError("The policy has no trainable parameters.")
    optimizer, schedule, ema = optimisers(params, config)
    step = 0
    state_path = out_dir / STATE_FILE
    if state_path.exists():
        step = _resume(state_path, policy, optimizer, schedule, ema, config, dataset)
    model: torch.nn.Module = policy
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(policy)
    steps_per_epoch = max(1, len(dataset) // world // config.batch_size)
    meta = {"train_config": asdict(config), "world_size": world, **(extra_meta or {})}
    log_path = out_dir / LOG_FILE
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        _truncate_log(log_path, step)
    started = time.time()
    last_loss = float("nan")
    bar = tqdm(
        total=config.steps,
        initial=step,
        desc=f"train {policy.config.method}",
        unit="step",
        disable=not progress or rank != 0,
        dynamic_ncols=True,
    )
    running = None
    # Closing the bar on an interruption too ends its line, so the message that follows
    # starts on a line of its own.
    try:
        while step < config.steps:
            epoch, done_in_epoch = divmod(step, steps_per_epoch)
            batches = dataset.iter_batches(config.batch_size, epoch, config.seed, rank, world)
            # A resumed run skips the batches its epoch had already used, so it replays exactly
            # what an uninterrupted run would have done.
            for _ in range(done_in_epoch):
                next(batches, None)
            for batch in batches:
                if step >= config.steps:
                    break
                batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
                loss = training_step(
                    model, batch, params, optimizer, schedule, ema, config.grad_clip, step
                )
                step += 1
                value = loss.item()
                running = value if running is None else 0.95 * running + 0.05 * value
                bar.update(1)
                bar.set_postfix(loss=f"{running:.4f}", lr=f"{schedule.get_last_lr()[0]:.1e}")
                if rank == 0 and (step % config.log_every == 0 or step == config.steps):
                    last_loss = running
                    with log_path.open("a") as f:
                        f.write(
                            json.dumps(
                                {
                                    "step": step,
                                    "loss": round(running, 6),
                                    "lr": schedule.get_last_lr()[0],
                                    "elapsed_s": round(time.time() - started, 2),
                                }
                            )
                            + "\n"
                        )
                keep = step in config.keep_steps
                if step % config.checkpoint_every == 0 or step == config.steps or keep:
                    if rank == 0:
                        _save(
                            out_dir,
                            policy,
                            optimizer,
                            schedule,
                            ema,
                            params,
                            step,
                            dataset,
                            config,
                            meta,
                        )
                        if keep:
                            _keep(out_dir, step)
                    if world > 1:
                        torch.distributed.barrier()
    finally:
        bar.close()
    if ema is not None:
        ema.copy_to(params)  # leave the policy holding the weights used for inference
    policy.eval()
    return {"step": step, "loss": last_loss, "seconds": round(time.time() - started, 2)}


def optimisers(params: list, config: TrainConfig) -> tuple:
    """`train`'s AdamW, its cosine learning-rate schedule with warm-up, and the EMA of the
    weights (None when `config.ema_power` is 0) for `params`."""
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    schedule = get_scheduler(
        "cosine",
        optimizer,
        num_warmup_steps=min(config.warmup_steps, config.steps // 4),
        num_training_steps=config.steps,
    )
    ema = (
        EMAModel(params, power=config.ema_power, use_ema_warmup=True)
        if config.ema_power > 0
        else None
    )
    return optimizer, schedule, ema


def training_step(model, batch, params, optimizer, schedule, ema, grad_clip: float, step: int):
    """One optimiser step of `train` on one batch: the loss, its gradient, clipping, the
    optimiser and learning-rate schedule, the EMA. Returns the loss (a tensor). A loss that is
    not finite raises ConfigError before any weight changes. `scripts/bench_train_step.py`
    times exactly this."""
    loss = model(batch)
    if not torch.isfinite(loss):
        raise ConfigError(f"The loss became {loss.item()} at step {step}; lower --lr.")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    schedule.step()
    if ema is not None:
        ema.step(params)
    return loss


def _save(out_dir, policy, optimizer, schedule, ema, params, step, dataset, config, meta) -> None:
    state = {
        "step": step,
        "policy_config": policy.config.to_dict(),
        "model": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "optimizer": optimizer.state_dict(),
        "schedule": schedule.state_dict(),
        "ema": ema.state_dict() if ema is not None else None,
        "rng": torch.get_rng_state(),
        "train_config": {k: getattr(config, k) for k in RESUME_FIELDS},
        "dataset_fingerprint": dataset.fingerprint,
    }
    tmp = out_dir / (STATE_FILE + ".tmp")
    torch.save(state, tmp)
    if ema is not None:
        ema.store(params)
        ema.copy_to(params)
    try:
        save_checkpoint(
            out_dir,
            policy,
            training_steps=step,
            dataset_fingerprint=dataset.fingerprint,
            half=config.half_weights,
            extra=meta,
        )
    finally:
        if ema is not None:
            ema.restore(params)
    os.replace(tmp, out_dir / STATE_FILE)


def _keep(out_dir: Path, step: int) -> None:
    """Copy the inference checkpoint just written into `<out_dir>/step_<step>/`."""
    kept = out_dir / f"step_{step}"
    kept.mkdir(exist_ok=True)
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        shutil.copy2(out_dir / name, kept / name)


def _same_config(recorded: dict | None, config: PolicyConfig) -> bool:
    """The recorded policy config means `config` (compared parsed, so that a state file
    written before the options were stored in full still matches)."""
    try:
        return recorded is not None and PolicyConfig.from_dict(recorded) == config
    except PolicyError:
        return False


def _resume(path: Path, policy, optimizer, schedule, ema, config: TrainConfig, dataset) -> int:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"{path} is corrupt and cannot be resumed from ({exc}); delete it to start over."
        ) from exc
    if not _same_config(state.get("policy_config"), policy.config):
        raise CheckpointError(
            f"{path} belongs to a run with another policy config; use a new --out or delete it."
        )
    # (State files written before these were recorded resume unchecked.)
    fingerprint = state.get("dataset_fingerprint")
    if fingerprint is not None and fingerprint != dataset.fingerprint:
        raise CheckpointError(
            f"{path} belongs to a run on another dataset (fingerprint {fingerprint}, this one "
            f"{dataset.fingerprint}); use a new --out, or --overwrite to start over."
        )
    recorded = state.get("train_config") or {}
    changed = [
        f"{key} {recorded[key]} -> {getattr(config, key)}"
        for key in RESUME_FIELDS
        if key in recorded and recorded[key] != getattr(config, key)
    ]
    if changed:
        raise CheckpointError(
            f"{path} belongs to a run with other training settings ({', '.join(changed)}); "
            "resume with the same settings, use a new --out, or --overwrite to start over."
        )
    policy.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    schedule.load_state_dict(state["schedule"])
    if ema is not None and state.get("ema") is not None:
        ema.load_state_dict(state["ema"])
    if state.get("rng") is not None:
        torch.set_rng_state(state["rng"])
    step = int(state["step"])
    if step > config.steps:
        raise CheckpointError(f"{path} is already at step {step}, past --steps {config.steps}.")
    return step


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past `step` (written after the checkpoint a run resumes from)."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
    path.write_text("".join(k + "\n" for k in keep))
