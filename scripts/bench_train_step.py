"""Time one training step of each method's preset here, and what the preset's run would take.

For every method of a task this builds the policy of its shipped checkpoint's config (its
normalizers too; random batches of the preset's batch size, so no dataset is needed) and
times `policy.train.training_step`, the step `diffcontrol train` takes: loss, backward,
gradient clipping, AdamW, learning-rate schedule, EMA. A row gives the median wall and CPU
time of a step, its FLOPs (torch's FlopCounterMode: matrix products and convolutions, forward
and backward), the GFLOP/s achieved against the machine's 1024 x 1024 float32 matrix-multiply
rate measured in the same run with the same threads, and the minutes the preset's steps take
at that speed. Diff-Control's row is its stage two as `diffcontrol train` runs it (the base
frozen; the base's image features computed once, where the preset allows it); its stage one
is the Diffusion Policy row. The load average before and after is printed: read the minutes
as this machine's at that load. Speed only, nothing trains; use it to plan long runs.

    python scripts/bench_train_step.py [--task drum] [--methods M ...] [--steps 15] [--threads 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TRAINED = ("image_bc", "modattn", "bcz_lstm", "diffusion_policy", "diff_control")


def random_batch(policy, batch_size: int, cached_features: bool, seed: int = 0) -> dict:
    """A training batch of the policy's shapes in raw units (what `WindowDataset` yields)."""
    import torch

    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    lo, hi = (policy.action_normalizer.low, policy.action_normalizer.high)
    window = (batch_size, cfg.window, cfg.action_dim)
    batch = {
        "action": lo + (hi - lo) * torch.rand(window, generator=g),
        "prev_action": lo + (hi - lo) * torch.rand(window, generator=g),
        "target_pos": torch.rand(batch_size, 3, generator=g),
        "ee_pos": torch.rand(batch_size, 3, generator=g),
    }
    if cfg.state_dim:
        batch["state"] = torch.rand(batch_size, cfg.state_dim, generator=g)
    if cfg.image_size and cached_features:
        batch["image_feature"] = torch.randn(batch_size, cfg.image_features, generator=g)
    elif cfg.image_size:
        batch["image"] = torch.rand(batch_size, 3, cfg.image_size, cfg.image_size, generator=g)
    if cfg.lang_dim:
        batch["lang"] = 0.1 * torch.randn(batch_size, cfg.lang_dim, generator=g)
    return batch


def stage_two_caches(task: str) -> bool:
    """Whether `diffcontrol train` computes the frozen base's image features once for this
    task's Diff-Control stage two (app.train._cache_frozen_features: no blocked-view augment,
    no blind transition rows)."""
    from app.presets import preset

    row = preset(task, "diff_control")
    return row.occlusion_swap == 0 and getattr(row.options, "blind_transition_prob", 0) == 0


def bench_method(task: str, method: str, steps: int, batch_size: int | None) -> dict:
    import torch

    from app.bench import _timed, window_flops
    from app.checkpoints import load_policy
    from app.presets import preset, train_preset
    from policy.train import TrainConfig, optimisers, training_step

    policy = load_policy(task, method)
    settings = train_preset(task, method)
    row = preset(task, method)
    planned = settings["steps"]
    if method == "diff_control":
        policy.freeze_base()
        planned = row.transition_steps or planned
        if row.transition_lr is not None:
            settings["lr"] = row.transition_lr
    settings["steps"] = planned
    if batch_size is not None:
        settings["batch_size"] = batch_size
    config = TrainConfig(**settings)
    cached = method == "diff_control" and stage_two_caches(task)
    batch = random_batch(policy, config.batch_size, cached)
    policy.train()
    params = list(policy.trainable_parameters())
    optimizer, schedule, ema = optimisers(params, config)
    step = lambda: training_step(  # noqa: E731
        policy, batch, params, optimizer, schedule, ema, config.grad_clip, 0
    )
    flops = window_flops(lambda: policy(batch).backward())
    optimizer.zero_grad(set_to_none=True)
    step()  # the first call allocates; not timed
    times = [_timed(step) for _ in range(steps)]
    wall = statistics.median(t[0] for t in times)
    cpu = statistics.median(t[1] for t in times)
    return {
        "method": method,
        "stage": "two (base frozen" + (", image features cached)" if cached else ")")
        if method == "diff_control"
        else "one",
        "batch_size": config.batch_size,
        "trainable_params": sum(p.numel() for p in params),
        "ms_per_step": round(wall, 1),
        "cpu_ms_per_step": round(cpu, 1),
        "gflop_per_step": round(flops / 1e9, 3),
        "gflops": round(flops / (wall / 1000.0) / 1e9, 1),
        "preset_steps": planned,
        "preset_minutes": round(planned * wall / 1000.0 / 60.0, 1),
        "torch_threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="Run it with nothing else on the machine; the load is printed.",
    )
    parser.add_argument("--task", default="drum", help="drum, duck or cosine (default: drum)")
    parser.add_argument(
        "--methods", nargs="+", default=None, help=f"default: all of {', '.join(TRAINED)}"
    )
    parser.add_argument("--steps", type=int, default=15, help="timed steps per row (median)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the preset's")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead")
    args = parser.parse_args(argv)

    from app.catalogue import task_names

    if args.task not in task_names():
        parser.error(f"unknown task {args.task!r}; known: {', '.join(task_names())}")
    methods = args.methods or list(TRAINED)
    unknown = [m for m in methods if m not in TRAINED]
    if unknown:
        parser.error(f"unknown or untrained method(s) {unknown}; choose from {', '.join(TRAINED)}")
    if args.steps < 1 or args.threads < 1 or (args.batch_size is not None and args.batch_size < 1):
        parser.error("--steps, --threads and --batch-size should be positive")

    import torch

    from app.bench import _load, sgemm_gflops
    from policy.errors import PolicyError

    torch.set_num_threads(args.threads)
    load_before = _load()
    rows = []
    for method in methods:
        try:
            rows.append(bench_method(args.task, method, args.steps, args.batch_size))
        except PolicyError as exc:
            print(f"{method}: cannot be timed: {exc}", file=sys.stderr)
            return 1
    sgemm, _ = sgemm_gflops()
    for row in rows:
        row["fraction_of_sgemm"] = round(row["gflops"] / sgemm, 3)
    result = {
        "task": args.task,
        "sgemm_gflops": sgemm,
        "load_before": load_before,
        "load_after": _load(),
        "cpus": os.cpu_count(),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"{args.task}: {args.threads} torch thread(s), {result['cpus']} CPUs, load "
        f"{load_before} -> {result['load_after']}, 1024^2 sgemm {sgemm} GFLOP/s"
    )
    print(
        f"{'method':<17} {'stage':<38} {'batch':>5} {'ms/step':>8} {'GFLOP':>7} "
        f"{'GFLOP/s':>8} {'of sgemm':>8} {'steps':>6} {'minutes':>8}"
    )
    for r in rows:
        print(
            f"{r['method']:<17} {r['stage']:<38} {r['batch_size']:>5} {r['ms_per_step']:>8} "
            f"{r['gflop_per_step']:>7} {r['gflops']:>8} {r['fraction_of_sgemm']:>8.0%} "
            f"{r['preset_steps']:>6} {r['preset_minutes']:>8}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
