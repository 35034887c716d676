"""Time the fast path's native step (policy/native.py) on the shipped duck checkpoints.

Prints, for Diffusion Policy and Diff-Control: the library's build time into an empty cache;
one denoising step alone in a loop at batch 1 to 16 (best of 5 x 200 calls), with float16
weight tables (the default, exact for the shipped float16 checkpoints) and with float32
tables; and a whole DDIM-10 window at batch 1 next to its observation encoding (medians of
200). docs/bench.md ("The native step") quotes it. Speed only; correctness is tests/test_fast.py.

    python scripts/bench_native_step.py [--batches 1 2 4 8 16]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def best_ms(call, repeats: int = 5, calls: int = 200) -> float:
    call()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            call()
        best = min(best, (time.perf_counter() - start) / calls * 1e3)
    return best


def median_ms(call, calls: int = 200) -> float:
    call()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    args = parser.parse_args()
    if any(b < 1 for b in args.batches):
        parser.error("--batches should be positive.")

    import torch

    import policy.native as native
    from app.bench import _obs
    from app.checkpoints import load_policy
    from policy.errors import ConfigError
    from policy.fast import LeanDenoiser, make_fast, set_inference_threads

    set_inference_threads(1)
    print(f"load {os.getloadavg()[0]:.2f}, 1 thread")
    cache = Path(tempfile.mkdtemp(prefix="native-bench-"))
    start = time.perf_counter()
    try:
        native.load_library(cache)
    except ConfigError as exc:
        print(f"no native step here: {exc}", file=sys.stderr)
        return 1
    print(f"library built in {time.perf_counter() - start:.2f} s (empty cache)")
    for method in ("diffusion_policy", "diff_control"):
        policy = load_policy("duck", method)
        cfg = policy.config
        w, a = cfg.window, cfg.action_dim
        transition = policy.transition if policy.uses_history else None
        net = LeanDenoiser(policy.unet, w, a, transition, stack=False).eval()
        for half in (True, False):
            step = native.NativeStep(net, cache, half=half)
            print(
                f"{method}, {'float16' if half else 'float32'} tables: {step.operations} "
                f"operations, {step.half_convs} of {step.convs} convolutions float16, "
                f"{step.weight_bytes / 1e6:.1f} MB of weights"
            )
            for b in args.batches:
                inputs = [
                    torch.randn(b, w, a),
                    torch.randn(b, net.film_size),
                    torch.tensor([1.2, 0.3, 0.8, 0.1, 0.2, 0.05]),
                    torch.zeros(b, w, a),
                ]
                if transition is not None:
                    inputs.append(torch.randn(b, a, w))
                ms = best_ms(lambda s=step, z=inputs: s(*z))
                print(f"  batch {b:2d}: {ms:.3f} ms per step, {ms / b:.3f} per sample")
        fast = make_fast(policy, backend="native", cache_dir=cache)
        obs = _obs(cfg)
        prev = policy.sample(obs)[:, 0] if policy.uses_history else None
        window = median_ms(lambda f=fast, o=obs, h=prev: f.sample(o, 1, h))
        encode = median_ms(lambda f=fast, o=obs: f.encode_obs(o))
        print(
            f"  DDIM-10 window, batch 1: {window:.2f} ms, of which encoding the observation {encode:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
