"""Time one exported denoising step in the forms `policy.fast` could write it, interleaved.

The fast path's step graph (policy/fast.py, graph version 4) writes Mish with a sigmoid and
applies each GroupNorm's affine to its (B, G, row) rows; version 3 used ONNX's Softplus and a
per-channel broadcast over (B, C, 1, T). This script exports the shipped checkpoint's step in
each form (the old ones by swapping the two functions back while exporting), checks that they
compute the same step, and times them in one process, call by call in turn, so that a change
of load hits every form alike (docs/bench.md has the figures). One more row, timing only,
leaves Mish and GroupNorm out (not the same function): what the rest of a step costs. For the
shipped form it also prints the operators left after onnxruntime's optimiser and the weight
bytes a step reads.

    python scripts/bench_graph_forms.py --task duck --method diff_control
"""

from __future__ import annotations

import argparse
import collections
import io
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

FORMS = {
    "v3: Softplus Mish, per-channel affine": ("softplus", "channels"),
    "sigmoid Mish, per-channel affine": ("sigmoid", "channels"),
    "v4: sigmoid Mish, row affine (shipped)": ("sigmoid", "rows"),
}
#: timing only: the step without Mish and GroupNorm
ABLATION = "without Mish and GroupNorm (timing only)"
SHIPPED = "v4: sigmoid Mish, row affine (shipped)"


def _channel_affine(self, x):
    """Version 3's GroupNorm in the exported layout."""
    c, t = int(self.weight.numel()), int(x.shape[-1])
    row = (c // self.groups) * t
    y = F.layer_norm(x.reshape(-1, row), (row,), eps=self.eps).reshape(-1, c, 1, t)
    return y * self.weight[:, None, None] + self.bias[:, None, None]


def export(step, args, names, mish: str, norm: str):
    import onnx

    from policy import fast

    saved = fast._mish, fast._Norm.forward
    if mish == "softplus":
        fast._mish = F.mish
    if mish == "none":
        fast._mish = lambda x: x
    if norm == "none":
        fast._Norm.forward = lambda self, x: x
    if norm == "channels":
        fast._Norm.forward = lambda self, x: (
            _channel_affine(self, x)
            if fast._ONNX_LAYOUT
            else F.group_norm(x, self.groups, self.weight, self.bias, self.eps)
        )
    buf = io.BytesIO()
    try:
        fast.export_graph(step, args, names, buf)
    finally:
        fast._mish, fast._Norm.forward = saved
    return onnx.load_from_string(buf.getvalue())


def optimised(model, step) -> None:
    """Print what onnxruntime's optimiser leaves of the shipped step, and its weight bytes."""
    import tempfile

    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.log_severity_level = 3
        options.optimized_model_filepath = str(Path(tmp) / "optimised.onnx")
        ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
        kinds = collections.Counter(
            n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node
        )
    weights = sum(t.numel() * t.element_size() for t in step.parameters())
    print(
        f"  after onnxruntime's optimiser: {sum(kinds.values())} operators "
        f"({dict(kinds.most_common(8))}); weights {weights / 1e6:.1f} MB"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="duck")
    p.add_argument("--method", default="diff_control", choices=["diffusion_policy", "diff_control"])
    p.add_argument("--rounds", type=int, default=30, help="rounds of interleaved timing")
    p.add_argument("--calls", type=int, default=50, help="calls per form per round")
    args = p.parse_args(argv)
    from app.checkpoints import load_policy
    from policy import fast

    torch.set_num_threads(1)
    policy = load_policy(args.task, args.method)
    w, a = policy.config.window, policy.config.action_dim
    transition = policy.transition if args.method == "diff_control" else None
    net = fast.LeanDenoiser(policy.unet, w, a, transition, stack=True).eval()
    step = fast.LeanStep(net).eval()
    example, names = fast.step_inputs(net)
    g = torch.Generator().manual_seed(0)
    feed = {
        "x": torch.randn(1, w, a, generator=g).numpy(),
        "film": torch.randn(1, net.film_size, generator=g).numpy(),
        "coef": np.array([1.1, 0.3, 0.9, 0.0, 0.2, 0.0], np.float32),
        "noise": np.zeros((1, w, a), np.float32),
        "control": torch.randn(1, a, w, generator=g).numpy(),
    }
    feed = {k: feed[k] for k in names}
    sessions = {}
    for label, (mish, norm) in {**FORMS, ABLATION: ("none", "none")}.items():
        model = export(step, example, names, mish, norm)
        sessions[label] = fast.ort_session(model.SerializeToString(), threads=1)
        kinds = collections.Counter(n.op_type for n in model.graph.node if n.op_type != "Constant")
        print(f"{label}: {sum(kinds.values())} operators exported ({dict(kinds.most_common(6))})")
        if label == SHIPPED:
            optimised(model, step)
    outs = {k: s.run(None, feed)[0] for k, s in sessions.items() if k != ABLATION}
    first = next(iter(outs.values()))
    for label, out in outs.items():
        print(f"{label}: max |difference| to the first form {np.abs(out - first).max():.2e}")
    times = collections.defaultdict(list)
    for _ in range(args.rounds):
        for label, s in sessions.items():
            t = time.perf_counter()
            for _ in range(args.calls):
                s.run(None, feed)
            times[label].append((time.perf_counter() - t) / args.calls * 1e3)
    print(
        f"\n{args.task} {args.method}, one step, batch 1, 1 thread, load {os.getloadavg()[0]:.2f}"
    )
    for label in [*FORMS, ABLATION]:
        print(
            f"  {label:42s} {np.median(times[label]):.3f} ms/step (min {np.min(times[label]):.3f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
