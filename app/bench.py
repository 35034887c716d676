"""`diffcontrol bench`: how fast the policies and the simulation run on this machine.

Policy rows: the latency of one policy call (one window, or a batch of windows for the same
observation as the web app's overlay draws) for Diffusion Policy and Diff-Control at the
network sizes the tasks use, with DDIM (10 steps) and DDPM (the full schedule); the median
over repeated calls after a warm-up. Weights are freshly initialised: latency does not depend
on their values. Simulation rows come from `app.bench_sim` when the scenes are installed.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from functools import partial

SIZES = ("cosine", "duck")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeats", type=int, default=15, help="timed calls per row (median taken)")
    p.add_argument(
        "--quick", action="store_true", help="fewer repeats and no DDPM rows (for tests)"
    )
    p.add_argument("--no-sim", action="store_true", help="skip the simulation rows")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def policy_rows(device: str, repeats: int, quick: bool) -> list[dict]:
    import torch

    from app.datasets import cosine_config
    from app.presets import method_options
    from policy.diff_control import DiffControlPolicy
    from policy.registry import build_policy

    rows = []
    for size in SIZES:
        base_cfg = (
            cosine_config("diffusion_policy")
            if size == "cosine"
            else _robot_config(size, method_options)
        )
        base = build_policy(base_cfg)
        policies = {"diffusion_policy": base, "diff_control": DiffControlPolicy.from_base(base)}
        samplers = (
            [("ddim", 10)] if quick else [("ddim", 10), ("ddpm", base.options.num_train_timesteps)]
        )
        for method, policy in policies.items():
            policy.to(device).eval()
            obs = _obs(base_cfg, device)
            prev = torch.zeros(1, base_cfg.window, base_cfg.action_dim, device=device)
            for sampler, steps in samplers:
                for batch in (1, 10):
                    n = max(3, repeats // (4 if sampler == "ddpm" else 1))
                    call = partial(
                        policy.sample,
                        obs,
                        num_samples=batch,
                        prev_action=prev,
                        sampler=sampler,
                        steps=steps,
                    )
                    rows.append(
                        {
                            "method": method,
                            "size": size,
                            "sampler": sampler,
                            "steps": steps,
                            "batch": batch,
                            "ms_median": _median_ms(call, n, device),
                            "repeats": n,
                        }
                    )
        rows += _bid_rows(base, base_cfg, device, repeats)
    return rows


def _bid_rows(base, base_cfg, device: str, repeats: int) -> list[dict]:
    """BID's latency per window (DDIM-10): N candidates in one batched call, with and
    without the weak model's N samples for forward contrast."""
    import torch

    from policy.bid import BidOptions, BidPolicy
    from policy.registry import build_policy

    obs = _obs(base_cfg, device)
    prev = torch.zeros(1, base_cfg.window, base_cfg.action_dim, device=device)
    rows = []
    for weak in (None, build_policy(base_cfg)):
        options = BidOptions(forward_contrast=weak is not None)
        policy = BidPolicy(base, weak, options).to(device).eval()
        call = partial(policy.sample, obs, prev_action=prev, sampler="ddim", steps=10)
        rows.append(
            {
                "method": "bid",
                "size": base_cfg.task,
                "sampler": "ddim",
                "steps": 10,
                "batch": 1,
                "candidates": options.candidates,
                "weak_model": weak is not None,
                "ms_median": _median_ms(call, repeats, device),
                "repeats": repeats,
            }
        )
    return rows


def _median_ms(call, repeats: int, device: str) -> float:
    """Median wall time of `call()` in ms over `repeats` runs after one warm-up."""
    import numpy as np
    import torch

    def timed() -> float:
        start = time.perf_counter()
        call()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return (time.perf_counter() - start) * 1000

    timed()
    return round(float(np.median([timed() for _ in range(repeats)])), 2)


def _robot_config(task, method_options):
    from policy.config import PolicyConfig

    try:
        from scenes import task_config

        tc = task_config(task)
        window, horizon = tc.window, tc.execution_horizon
    except ImportError:
        window, horizon = 24, 12
    return PolicyConfig(
        method="diffusion_policy",
        task=task,
        action_dim=7,
        window=window,
        execution_horizon=horizon,
        state_dim=7,
        image_size=96,
        lang_dim=384,
        method_options=method_options(task, "diffusion_policy"),
    )


def _obs(cfg, device):
    import torch

    obs = {}
    if cfg.state_dim:
        obs["state"] = torch.zeros(1, cfg.state_dim, device=device)
    if cfg.image_size:
        obs["image"] = torch.rand(1, 3, cfg.image_size, cfg.image_size, device=device)
    if cfg.lang_dim:
        obs["lang"] = torch.zeros(1, cfg.lang_dim, device=device)
    return obs


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli import CliError
    from policy.train import resolve_device

    if args.repeats < 1:
        raise CliError("--repeats should be at least 1.")
    resolve_device(args.device)
    repeats = 3 if args.quick else args.repeats
    rows = policy_rows(args.device, repeats, args.quick)
    ratio = {}
    for size in SIZES:
        dp = next(
            r
            for r in rows
            if r["size"] == size
            and r["method"] == "diffusion_policy"
            and r["sampler"] == "ddim"
            and r["batch"] == 1
        )
        dc = next(
            r
            for r in rows
            if r["size"] == size
            and r["method"] == "diff_control"
            and r["sampler"] == "ddim"
            and r["batch"] == 1
        )
        ratio[size] = round(dc["ms_median"] / dp["ms_median"], 3)
    sim_rows = []
    if not args.no_sim:
        try:
            from app.bench_sim import simulation_rows
        except ImportError:
            sim_rows = []
        else:
            sim_rows = simulation_rows(quick=args.quick)
    result = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "torch_threads": torch.get_num_threads(),
            "device": args.device,
        },
        "rows": rows,
        # DDIM-10, batch 1, at the arm tasks' size (the one that runs in the control loop)
        "diff_control_over_diffusion_policy": ratio["duck"],
        "diff_control_over_diffusion_policy_by_size": ratio,
        "simulation": sim_rows,
    }
    if not args.json:
        print(f"{'method':>18} {'size':>7} {'sampler':>7} {'steps':>5} {'batch':>5} {'ms':>9}")
        for r in rows:
            name = r["method"] + (" +weak" if r.get("weak_model") else "")
            print(
                f"{name:>18} {r['size']:>7} {r['sampler']:>7} {r['steps']:>5} {r['batch']:>5} {r['ms_median']:>9.2f}"
            )
        print(f"Diff-Control / Diffusion Policy (DDIM-10, batch 1): {ratio}")
        for r in sim_rows:
            print(f"{r['name']}: {r['value']} {r['unit']}")
    else:
        print(json.dumps(result))
    return 0
