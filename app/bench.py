"""`diffcontrol bench`: how fast the shipped policies and the simulation run on this machine.

Policy rows time one `sample` call of each shipped checkpoint of a task (built from its own
config.json) on two paths in the same process, interleaved call by call: eager (the policy's
own `sample`) and fast (`policy.fast.make_fast`). For each method and each number of samples
(1, and the demo's 8 and 32) a row gives the median wall time and CPU time of the call, the
FLOPs of the window (torch's FlopCounterMode on the eager call: matrix products and
convolutions) and the GFLOP/s achieved. Beside them, measured in the same run with the same
threads: the machine's 1024 x 1024 float32 matrix-multiply rate, the load average before and
after, the first-call cost of each path (the fast path's export or cache load, then its first
call), the Diff-Control / Diffusion Policy ratio and the fast / eager ratio. `--load N` also
measures the DDIM rows again with N busy processes beside the bench (bounded in time, stopped
by the bench) and prints loaded / quiet. Simulation rows come from `app.bench_sim`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import sys
import time
from pathlib import Path

BATCHES = (1, 8, 32)


def method_order() -> tuple[str, ...]:
    """The methods timed, in the catalogue's order (read at each call, never a copy)."""
    from app.catalogue import method_names

    return method_names()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="duck", help="task whose shipped checkpoints are timed")
    p.add_argument("--repeats", type=int, default=15, help="timed calls per row (median taken)")
    p.add_argument(
        "--quick", action="store_true", help="3 repeats, batch 1 only, no simulation (for tests)"
    )
    p.add_argument("--ddpm", action="store_true", help="also time DDPM (full schedule), batch 1")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch/onnxruntime threads (default: policy.fast.set_inference_threads: "
        "$DIFFCONTROL_THREADS or 1)",
    )
    p.add_argument(
        "--load",
        type=int,
        default=0,
        metavar="N",
        help="also time the DDIM rows with N busy processes beside the bench",
    )
    p.add_argument(
        "--candidates",
        action="store_true",
        help="instead: time one denoising step through each way of running it (the "
        "comparison the fast path was chosen by, docs/bench.md)",
    )
    p.add_argument(
        "--inductor",
        action="store_true",
        help="with --candidates, also torch.compile (minutes of compilation)",
    )
    p.add_argument("--no-sim", action="store_true", help="skip the simulation rows")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")


# ---- measurement helpers ----------------------------------------------------------------


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _timed(call) -> tuple[float, float]:
    """(wall ms, CPU ms of this thread) of one call."""
    wall, cpu = time.perf_counter(), time.thread_time()
    call()
    return (time.perf_counter() - wall) * 1000.0, (time.thread_time() - cpu) * 1000.0


def interleaved(calls: dict[str, object], repeats: int) -> dict[str, dict[str, float]]:
    """Median wall and CPU ms of each call, the calls alternating within every repeat so a
    change of load hits all of them alike. One untimed call each first."""
    import numpy as np

    for call in calls.values():
        call()
    wall = {k: [] for k in calls}
    cpu = {k: [] for k in calls}
    for _ in range(repeats):
        for key, call in calls.items():
            w, c = _timed(call)
            wall[key].append(w)
            cpu[key].append(c)
    return {
        k: {"ms": round(float(np.median(wall[k])), 3), "cpu_ms": round(float(np.median(cpu[k])), 3)}
        for k in calls
    }


def sgemm_gflops(repeats: int = 7) -> tuple[float, float]:
    """The machine's float32 1024 x 1024 matrix-multiply rate with torch's current threads:
    (per wall second, per CPU second of the calling thread)."""
    import numpy as np
    import torch

    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    torch.mm(a, b)
    times = np.array([_timed(lambda: torch.mm(a, b)) for _ in range(repeats)])
    wall, cpu = np.median(times, axis=0)
    return round(2 * 1024**3 / (wall / 1000.0) / 1e9, 1), round(
        2 * 1024**3 / (cpu / 1000.0) / 1e9, 1
    )


def window_flops(call) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        call()
    return int(counter.get_total_flops())


def _busy(deadline: float) -> None:
    """A load-generator process: single-threaded matrix products until `deadline`."""
    import numpy as np

    os.environ["OMP_NUM_THREADS"] = "1"
    a = np.random.rand(256, 256)
    while time.time() < deadline:
        a = (a @ a) / 256.0


class LoadGenerator:
    """N busy processes; each stops by itself at the deadline even if the bench dies."""

    def __init__(self, processes: int, seconds: float) -> None:
        ctx = multiprocessing.get_context("spawn")
        deadline = time.time() + seconds
        self.procs = [
            ctx.Process(target=_busy, args=(deadline,), daemon=True) for _ in range(processes)
        ]

    def __enter__(self) -> LoadGenerator:
        for p in self.procs:
            p.start()
        time.sleep(1.0)  # let them start spinning before anything is timed
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            p.join(timeout=5)


# ---- the policy rows -------------------------------------------------------------------


def _obs(cfg):
    import torch

    g = torch.Generator().manual_seed(0)
    obs = {}
    if cfg.state_dim:
        obs["state"] = torch.rand(1, cfg.state_dim, generator=g)
    if cfg.image_size:
        obs["image"] = torch.rand(1, 3, cfg.image_size, cfg.image_size, generator=g)
    if cfg.lang_dim:
        obs["lang"] = 0.1 * torch.randn(1, cfg.lang_dim, generator=g)
    return obs


def load_policies(task: str) -> dict[str, object]:
    """method -> the shipped policy of `task`, in `method_order()`; methods without a
    checkpoint are left out. A Diff-Control gated to blocked frames comes ungated, so that
    its row times the transition model (what it runs whenever the camera is blocked)."""
    from app.checkpoints import available_methods, load_policy

    usable = {m for m, why in available_methods(task).items() if why is None}
    policies = {m: load_policy(task, m) for m in method_order() if m in usable}
    # The duck's Diff-Control runs its transition model only on blocked frames, and the
    # bench's frames are not the board: time the transition model's path, the dearer one.
    if hasattr(policies.get("diff_control"), "ungated"):
        policies["diff_control"] = policies["diff_control"].ungated()
    return policies


def first_calls(policies: dict, obs: dict) -> tuple[dict, list[dict]]:
    """Build each method's fast sampler, timing the build and both paths' first call."""
    import torch

    from policy.fast import default_cache_dir, make_fast, sampler_backend

    cache = default_cache_dir()
    fast, rows = {}, []
    for method, policy in policies.items():
        before = set(cache.glob("*.onnx")) if cache.exists() else set()
        start = time.perf_counter()
        fast[method] = make_fast(policy)
        build_s = time.perf_counter() - start
        exported = len(set(cache.glob("*.onnx")) - before) if cache.exists() else 0
        prev = policy.sample(obs)[:, 0] if policy.uses_history else None
        with torch.no_grad():
            eager_ms = _timed(lambda p=policy, h=prev: p.sample(obs, 1, h))[0]
            fast_ms = _timed(lambda s=fast[method], h=prev: s.sample(obs, 1, h))[0]
        rows.append(
            {
                "method": method,
                "backend": sampler_backend(fast[method]),
                "fast_build_s": round(build_s, 2),
                "graphs_exported": exported,
                "fast_first_ms": round(fast_ms, 2),
                "eager_first_ms": round(eager_ms, 2),
            }
        )
    return fast, rows


def policy_rows(policies, fast, obs, batches, repeats, sampler, steps, phase) -> list[dict]:
    """Rows for every method and path at each batch; all calls of one batch are interleaved,
    so the Diff-Control / Diffusion Policy and fast / eager ratios compare like with like."""
    import torch

    rows = []
    prevs = {m: p.sample(obs)[:, 0] if p.uses_history else None for m, p in policies.items()}
    for n in batches:
        calls, flops = {}, {}
        for method, policy in policies.items():
            kwargs = {"sampler": sampler, "steps": steps} if policy.stochastic else {}

            def eager(p=policy, n=n, h=prevs[method], kw=kwargs):
                with torch.no_grad():
                    return p.sample(obs, n, h, **kw)

            def quick(s=fast[method], n=n, h=prevs[method], kw=kwargs):
                return s.sample(obs, n, h, **kw)

            flops[method] = window_flops(eager)
            calls[(method, "eager")], calls[(method, "fast")] = eager, quick
        for (method, path), t in interleaved(calls, repeats).items():
            policy = policies[method]
            rows.append(
                {
                    "method": method,
                    "sampler": sampler if policy.stochastic else "-",
                    "steps": steps if policy.stochastic else 0,
                    "batch": n,
                    "path": path,
                    "backend": _backend(path, fast[method], policy, n),
                    "ms_median": t["ms"],
                    "cpu_ms_median": t["cpu_ms"],
                    "mflop": round(flops[method] / 1e6, 1),
                    "gflops": round(flops[method] / (t["ms"] / 1000.0) / 1e9, 2),
                    "gflops_per_cpu_s": round(flops[method] / (t["cpu_ms"] / 1000.0) / 1e9, 2),
                    "repeats": repeats,
                    "phase": phase,
                    "load": _load(),
                }
            )
    return rows


def _backend(path: str, sampler, policy, n: int) -> str:
    from policy.fast import hands_to_eager, sampler_backend

    if path == "eager":
        return "eager"
    if policy.stochastic and hands_to_eager(sampler_backend(sampler), n):
        return "eager(N)"  # the fast path hands calls this large to the policy's own sample
    return sampler_backend(sampler)


def _pick(rows, method, path, batch=1, phase="quiet", sampler="ddim"):
    for r in rows:
        if (r["method"], r["path"], r["batch"], r["phase"]) == (method, path, batch, phase) and (
            r["sampler"] in (sampler, "-")
        ):
            return r
    return None


def summary(rows: list[dict], load: int) -> dict:
    """The ratios the issue's targets are stated in (DDIM rows, batch 1)."""
    out: dict = {"diff_control_over_diffusion_policy": {}, "fast_over_eager": {}}
    for path in ("eager", "fast"):
        dp, dc = _pick(rows, "diffusion_policy", path), _pick(rows, "diff_control", path)
        if dp and dc:
            out["diff_control_over_diffusion_policy"][path] = round(
                dc["ms_median"] / dp["ms_median"], 3
            )
    for method in method_order():
        e, f = _pick(rows, method, "eager"), _pick(rows, method, "fast")
        if e and f:
            out["fast_over_eager"][method] = round(f["ms_median"] / e["ms_median"], 3)
    if load:
        phase = f"load{load}"
        out[f"{phase}_over_quiet"] = {}
        for method in method_order():
            for path in ("eager", "fast"):
                q, loaded = _pick(rows, method, path), _pick(rows, method, path, phase=phase)
                if q and loaded:
                    out[f"{phase}_over_quiet"][f"{method}/{path}"] = round(
                        loaded["ms_median"] / q["ms_median"], 2
                    )
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli import CliError
    from policy.fast import set_inference_threads

    if args.repeats < 1:
        raise CliError("--repeats should be at least 1.")
    if args.load < 0:
        raise CliError("--load should be 0 or more processes.")
    threads = set_inference_threads(args.threads)
    repeats = 3 if args.quick else args.repeats
    if args.candidates:
        load_before = _load()
        rows = candidate_rows(args.task, repeats, args.inductor)
        result = {"threads": threads, "load_before": load_before, "candidates": rows}
        if args.json:
            print(json.dumps(result))
        else:
            print(f"one denoising step, N=1, {threads} thread(s), load {load_before}")
            for r in rows:
                print(
                    f"{r['method']:>16}  {r['candidate']:<58} {r['ms_median']:>8.3f} ms "
                    f"{r['cpu_ms_median']:>8.3f} cpu ms  load {r['load'][0]}"
                )
        return 0
    batches = (1,) if args.quick else BATCHES
    load_before = _load()
    policies = load_policies(args.task)
    if not policies:
        raise CliError(f"No shipped checkpoint loads for task {args.task!r}.")
    some = next(iter(policies.values()))
    obs = _obs(some.config)
    gemm = sgemm_gflops()
    fast, first = first_calls(policies, obs)
    diffusion = next((p for p in policies.values() if p.stochastic), None)
    steps = diffusion.options.inference_steps if diffusion else 10
    rows = policy_rows(policies, fast, obs, batches, repeats, "ddim", steps, "quiet")
    if args.ddpm and diffusion is not None:
        stochastic = {m: p for m, p in policies.items() if p.stochastic}
        full = diffusion.options.num_train_timesteps
        rows += policy_rows(
            stochastic, fast, obs, (1,), max(3, repeats // 4), "ddpm", full, "quiet"
        )
    gemm_loaded = None
    if args.load:
        with LoadGenerator(args.load, seconds=1800):
            gemm_loaded = sgemm_gflops()
            rows += policy_rows(
                policies, fast, obs, (1,), repeats, "ddim", steps, f"load{args.load}"
            )
    sim_rows = []
    if not (args.no_sim or args.quick):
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
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
            "threads": threads,
            "sgemm_1024_gflops": gemm[0],
            "sgemm_1024_gflops_per_cpu_s": gemm[1],
            "sgemm_1024_gflops_loaded": gemm_loaded and gemm_loaded[0],
            "load_before": load_before,
            "load_after": _load(),
        },
        "task": args.task,
        "first_call": first,
        "rows": rows,
        **summary(rows, args.load),
        "simulation": sim_rows,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print_table(result)
    return 0


def print_table(result: dict) -> None:
    m = result["machine"]
    print(
        f"{m['cpus']} CPUs, {m['threads']} thread(s), torch {m['torch']}; "
        f"sgemm 1024: {m['sgemm_1024_gflops']} GFLOP/s ({m['sgemm_1024_gflops_per_cpu_s']} per CPU s); load {m['load_before']} -> {m['load_after']}"
    )
    print(f"\nfirst call ({result['task']}):")
    for r in result["first_call"]:
        print(
            f"  {r['method']:>16}: fast ({r['backend']}) built in {r['fast_build_s']} s "
            f"({r['graphs_exported']} graphs exported), first call {r['fast_first_ms']} ms; "
            f"eager first call {r['eager_first_ms']} ms"
        )
    head = f"{'method':>16} {'sampler':>7} {'N':>3} {'path':>5} {'backend':>11} {'ms':>8} {'cpu ms':>8} {'MFLOP':>7} {'GFLOP/s':>7} {'/cpu s':>7} {'phase':>6}  load"
    print("\n" + head)
    for r in result["rows"]:
        print(
            f"{r['method']:>16} {r['sampler']:>7} {r['batch']:>3} {r['path']:>5} {r['backend']:>11} "
            f"{r['ms_median']:>8.2f} {r['cpu_ms_median']:>8.2f} {r['mflop']:>7.1f} {r['gflops']:>7.2f} "
            f"{r['gflops_per_cpu_s']:>7.2f} {r['phase']:>6}  {r['load'][0]}"
        )
    print(
        f"\nDiff-Control / Diffusion Policy (DDIM, N=1): {result['diff_control_over_diffusion_policy']}"
    )
    print(f"fast / eager (N=1): {result['fast_over_eager']}")
    for key, value in result.items():
        if key.endswith("_over_quiet"):
            print(f"{key.replace('_', ' ')}: {value}")
    for r in result["simulation"]:
        print(f"{r['name']}: {r['value']} {r['unit']}")


# ---- the comparison the fast path was chosen by ------------------------------------------


def candidate_rows(task: str, repeats: int, inductor: bool) -> list[dict]:
    """One denoising step (N=1) of the shipped Diffusion Policy and Diff-Control through each
    way of running it, interleaved: the eager `predict_noise`, the restructured network in
    eager torch (transition model stacked or separate), TorchScript (trace, freeze,
    optimize_for_inference), the native C step (policy/native.py; unstacked), onnxruntime,
    and (with `inductor`) torch.compile."""
    import tempfile
    import warnings

    import torch

    from policy.fast import LeanDenoiser, LeanStep, _OrtModule, onnxruntime_available

    policies = load_policies(task)
    obs = _obs(next(iter(policies.values())).config)
    rows = []
    for method in ("diffusion_policy", "diff_control"):
        if method not in policies:
            continue
        policy = policies[method]
        cfg = policy.config
        w, a = cfg.window, cfg.action_dim
        transition = policy.transition if policy.uses_history else None
        with torch.no_grad():
            feature = policy.encode_obs(obs)
            x = torch.randn(1, w, a)
            prev = torch.zeros(1, w, a) if transition is not None else None
            t = torch.full((1,), policy.options.num_train_timesteps // 2)
            calls = {
                "eager predict_noise": lambda p=policy, z=(x, t, feature, prev): p.predict_noise(*z)
            }
            coef, noise = torch.tensor([1.0, 0.1, 0.9, 0.0, 0.3, 0.0]), torch.zeros(1, w, a)
            variants = (
                {"stacked": True, "separate": False} if transition is not None else {"": True}
            )
            tmp = tempfile.mkdtemp(prefix="diffcontrol-candidates-")
            for label, stack in variants.items():
                net = LeanDenoiser(policy.unet, w, a, transition, stack=stack).eval()
                step = LeanStep(net).eval()
                film = net.film_table(t, feature)[0].contiguous()
                ctrl = net.control_input(prev) if transition is not None else None
                args = (x, film, coef, noise) + ((ctrl,) if ctrl is not None else ())
                tag = f" ({label})" if label else ""
                calls[f"restructured, eager torch{tag}"] = lambda s=step, z=args: s(*z)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    traced = torch.jit.optimize_for_inference(
                        torch.jit.freeze(torch.jit.trace(step, args))
                    )
                calls[f"restructured, TorchScript{tag}"] = lambda s=traced, z=args: s(*z)
                if not stack or transition is None:  # the native step runs the copy after
                    try:
                        from policy.errors import ConfigError
                        from policy.native import NativeStep

                        native_step = NativeStep(net, Path(tmp))
                        calls[f"restructured, native C{tag}"] = lambda s=native_step, z=args: s(*z)
                    except ConfigError as exc:
                        print(f"(no native candidate: {exc})", file=sys.stderr)
                if onnxruntime_available():
                    names = ["x", "film", "coef", "noise", "control"][: len(args)]
                    path = Path(tmp) / f"{method}-{label or 'base'}.onnx"
                    ort_step = _OrtModule(step, args, names, path, torch.get_num_threads())
                    calls[f"restructured, onnxruntime{tag}"] = lambda s=ort_step, z=args: s(*z)
                if inductor:
                    start = time.perf_counter()
                    compiled = torch.compile(step, fullgraph=True, dynamic=False)
                    compiled(*args)
                    compile_s = time.perf_counter() - start
                    key = f"restructured, torch.compile{tag} (compiled in {compile_s:.0f} s)"
                    calls[key] = lambda s=compiled, z=args: s(*z)
            flops = window_flops(calls["eager predict_noise"])
            for name, tm in interleaved(calls, repeats).items():
                rows.append(
                    {
                        "method": method,
                        "candidate": name,
                        "ms_median": tm["ms"],
                        "cpu_ms_median": tm["cpu_ms"],
                        "mflop": round(flops / 1e6, 2),
                        "load": _load(),
                    }
                )
    return rows
