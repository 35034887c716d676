"""Regenerate the paper's evaluation from the shipped checkpoints, in one command.

    python -m app.reproduce [--trials 25] [--occlusion-trials 10] [--methods ...]
                            [--tasks ...] [--out docs/results] [--quick] [--fresh]

For every (task, method) with a checkpoint under assets/checkpoints/<task>/<method>/ (or
$DIFFCONTROL_ASSETS) it runs `app.rollout.evaluate_task`, the same closed loop and seeds as
`diffcontrol eval` (episode seeds 10_000 + seed + i); then the duck with the camera blocked from
`OCCLUDE_FROM_STEP` on (`--occlusion-trials` per method); then the drum sampling experiment
(Fig. 8): `--samples` windows per method at the expert's hover pose before its first strike and
after its third. It writes

    <out>/table.md        Table II: methods x (duck, drum) success, durations, execution gaps,
                          occluded duck success, each beside the paper's number
    <out>/results.json    everything, with the command line, machine, date and git commit
    <out>/*.png           success, execution gap, drum sampling and occlusion figures
    <out>/cache/*.json    one file per finished piece, keyed by (experiment, task, method,
                          trials, seed, checkpoint fingerprint); a rerun skips those
                          (--fresh ignores them)

Methods without a checkpoint are listed as "not trained". Nothing here is tuned to the
result: the seeds, the trial counts and the occlusion step are fixed before any rollout.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TASKS = ("duck", "drum")
#: Table II's row order (the paper's).
METHODS = ("image_bc", "modattn", "bcz_lstm", "diffusion_policy", "diff_control")
NAMES = {
    "image_bc": "Image-BC",
    "modattn": "ModAttn",
    "bcz_lstm": "BC-Z LSTM",
    "diffusion_policy": "Diffusion Policy",
    "diff_control": "Diff-Control",
}
#: The paper's success rates on the real robot (Table II, Fig. 7 right), fractions.
PAPER = {
    "image_bc": {"duck": 0.16, "drum": 0.00, "duck_occluded": 0.00},
    "modattn": {"duck": 0.12, "drum": 0.00, "duck_occluded": 0.00},
    "bcz_lstm": {"duck": 0.36, "drum": 0.00, "duck_occluded": 0.10},
    "diffusion_policy": {"duck": 0.76, "drum": 0.24, "duck_occluded": 0.50},
    "diff_control": {"duck": 0.84, "drum": 0.72, "duck_occluded": 0.80},
}
#: Bump when a cached piece would no longer mean the same thing.
CACHE_VERSION = 1
QUICK = {"trials": 2, "occlusion_trials": 2, "samples": 4}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trials", type=int, help="rollouts per (task, method) (default 25; --quick: 2)"
    )
    p.add_argument(
        "--occlusion-trials",
        type=int,
        help="duck rollouts per method with the camera blocked (default 10; --quick: 2)",
    )
    p.add_argument(
        "--samples",
        type=int,
        help="windows sampled per method at the drum's hover pose (default 10; --quick: 4)",
    )
    p.add_argument("--methods", nargs="+", default=list(METHODS), metavar="METHOD")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), metavar="TASK")
    p.add_argument("--seed", type=int, default=0, help="first evaluation seed offset (default 0)")
    p.add_argument(
        "--out", help="output folder (default docs/results; --quick: docs/results/quick)"
    )
    p.add_argument(
        "--quick", action="store_true", help="a smoke run: 2 trials, 2 occluded, 4 samples"
    )
    p.add_argument("--fresh", action="store_true", help="ignore cached pieces and redo them")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


@dataclass(frozen=True)
class Piece:
    """One cached unit of work: an evaluation, an occluded evaluation or a sampling run."""

    kind: str  # "eval" | "occlusion" | "sampling"
    task: str
    method: str
    count: int  # trials, or samples for "sampling"

    @property
    def episodes(self) -> int:
        """Progress-bar weight: rollouts (the sampling run replays one expert episode)."""
        return 1 if self.kind == "sampling" else self.count


def _settings(args: argparse.Namespace) -> dict:
    from app.cli import CliError

    defaults = QUICK if args.quick else {"trials": 25, "occlusion_trials": 10, "samples": 10}
    out = {k: getattr(args, k) if getattr(args, k) is not None else v for k, v in defaults.items()}
    for key, value in out.items():
        if value < 1:
            raise CliError(f"--{key.replace('_', '-')} should be at least 1. Got {value}.")
    bad = [m for m in args.methods if m not in METHODS]
    if bad:
        raise CliError(f"Unknown method(s) {', '.join(bad)}; expected {', '.join(METHODS)}.")
    bad = [t for t in args.tasks if t not in TASKS]
    if bad:
        raise CliError(f"Unknown task(s) {', '.join(bad)}; expected {', '.join(TASKS)}.")
    out["methods"] = [m for m in METHODS if m in args.methods]
    out["tasks"] = [t for t in TASKS if t in args.tasks]
    default_out = REPO / "docs" / "results" / ("quick" if args.quick else "")
    out["out"] = Path(args.out) if args.out else default_out
    return out


def checkpoint_fingerprint(task: str, method: str) -> dict:
    """What identifies a checkpoint's weights: config.json's saved_at and training_steps."""
    from app.checkpoints import checkpoint_dir
    from policy.checkpoint import read_checkpoint_config

    path = checkpoint_dir(task, method)
    meta = read_checkpoint_config(path)
    key = f"{meta.get('saved_at')}|{meta.get('training_steps')}"
    weights = path / "model.safetensors"
    return {
        "path": str(path),
        "saved_at": meta.get("saved_at"),
        "training_steps": meta.get("training_steps"),
        "dataset_fingerprint": meta.get("dataset_fingerprint"),
        "weights_dtype": meta.get("weights_dtype"),
        "weights_bytes": weights.stat().st_size if weights.exists() else None,
        "fingerprint": hashlib.sha1(key.encode()).hexdigest()[:12],
    }


def _cache_path(cache: Path, piece: Piece, seed: int, fingerprint: str) -> Path:
    return cache / (
        f"{piece.kind}-{piece.task}-{piece.method}-n{piece.count}-s{seed}-{fingerprint}.json"
    )


def _read_cache(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # missing, or cut off by an interruption: redo it
    return data if data.get("cache_version") == CACHE_VERSION else None


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=True) + "\n")
    os.replace(tmp, path)  # an interrupted write never leaves half a file behind


# ---- the drum sampling experiment (Fig. 8) --------------------------------------------------


def hover_moments(image_size: int, seed: int = 10_000) -> dict:
    """Replay the drum expert for one episode and return its two hover moments.

    "before": the step at which the expert issues its first strike (the arm still hovers);
    "after": the first step of its rest after the third strike. For each: the observation,
    the episode's instruction, the previous window in the training convention (the expert's
    actions [t - h, t - h + W), the window a policy executing h per call generated h steps
    earlier, padded with the last action past the episode's end as the dataset pads), the
    expert's own next window actions[t : t + W], and the drum head's height.
    """
    import numpy as np

    import scenes

    cfg = scenes.task_config("drum")
    env = scenes.make("drum", image_size=image_size)
    try:
        obs, info = env.reset(seed=seed)
        expert = scenes.expert(env)
        observations, actions, phases = [], [], []
        done = False
        while not done:
            action = expert(obs, info)
            observations.append(obs)
            actions.append(action)
            phases.append(expert.phase)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        head_z = float(info["target_pos"][2])
        instruction = env.unwrapped.instruction
    finally:
        env.close()
    if not info["success"]:
        raise RuntimeError(f"The drum expert failed on seed {seed} ({info['failure']}).")
    actions = np.asarray(actions)
    steps = {
        "before": phases.index("strike"),
        "after": phases.index("rest"),
    }
    W, h = cfg.window, cfg.execution_horizon
    last = len(actions) - 1

    def window(start: int) -> np.ndarray:
        return actions[np.clip(np.arange(start, start + W), 0, last)]

    out = {}
    for name, t in steps.items():
        out[name] = {
            "step": t,
            "obs": observations[t],
            "prev_window": window(t - h),
            "expert_window": window(t),
            "hover_z": float(observations[t]["ee_pose"][2]),
        }
    return {"moments": out, "head_z": head_z, "instruction": instruction, "seed": seed}


MOMENT_LABELS = {"before": "before 1st strike", "after": "after 3rd strike"}


def drum_sampling(executor, moments: dict, num_samples: int, seed: int) -> dict:
    """`num_samples` windows per moment from `executor`, conditioned (if it reads history) on
    the expert's previous window. z is reported in cm above the drum head; a sample "strikes"
    if its z goes below half way between the hover height and the head."""
    import numpy as np

    from app.observation import policy_obs
    from policy.language import get_text_encoder

    lang = None
    if executor.config.lang_dim is not None:
        lang = get_text_encoder().encode([moments["instruction"]])[0]
    head = moments["head_z"]
    out = {}
    for name, m in moments["moments"].items():
        executor.reset(seed=seed)
        samples = executor.sample(
            policy_obs(m["obs"], lang), num_samples=num_samples, prev_window=m["prev_window"]
        )
        z = (samples[:, :, 2] - head) * 100.0
        threshold = (m["hover_z"] - head) * 100.0 / 2.0
        out[name] = {
            "label": MOMENT_LABELS[name],
            "step": m["step"],
            "samples_z_cm": z.round(3).tolist(),
            "expert_z_cm": ((m["expert_window"][:, 2] - head) * 100.0).round(3).tolist(),
            "prev_window_z_cm": ((m["prev_window"][:, 2] - head) * 100.0).round(3).tolist(),
            "strike_below_cm": round(float(threshold), 3),
            "strike_fraction": float(np.mean(z.min(axis=1) < threshold)),
            "conditioned_on_prev_window": bool(executor.policy.uses_history),
        }
    return out


# ---- running the pieces -----------------------------------------------------------------


def _run_piece(piece: Piece, seed: int, device: str, progress: bool, moments_for) -> dict:
    from app.checkpoints import load_executor
    from app.rollout import evaluate_task

    executor = load_executor(piece.task, piece.method, device=device, seed=seed)
    if piece.kind == "sampling":
        moments = moments_for(executor.config.image_size or 96)
        return {"sampling": drum_sampling(executor, moments, piece.count, seed)}
    from app.catalogue import EvalRequest

    request = EvalRequest(
        trials=piece.count, seed=seed, occlude=piece.kind == "occlusion", progress=progress
    )
    metrics = evaluate_task(executor, piece.task, request)
    return {"metrics": metrics}


def _machine() -> dict:
    import platform

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
    }


def _git() -> dict:
    import subprocess

    def git(*cmd: str) -> str | None:
        try:
            res = subprocess.run(
                ["git", *cmd], cwd=REPO, capture_output=True, text=True, timeout=20
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    status = git("status", "--porcelain", "--untracked-files=no")
    return {
        "commit": git("rev-parse", "HEAD"),
        "dirty": bool(status) if status is not None else None,
    }


def run(args: argparse.Namespace) -> int:
    from app.cli import CliError

    settings = _settings(args)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch
    from tqdm.auto import tqdm

    from app.checkpoints import assets_dir, available_methods
    from policy.train import resolve_device

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    resolve_device(args.device)
    out: Path = settings["out"]
    cache = out / "cache"
    seed = args.seed
    progress = not args.no_progress

    # What is trained, and the plan.
    not_trained: dict[str, dict[str, str]] = {}
    checkpoints: dict[str, dict[str, dict]] = {}
    pieces: list[Piece] = []
    for task in settings["tasks"]:
        status = available_methods(task)
        for method in settings["methods"]:
            if status[method] is not None:
                not_trained.setdefault(task, {})[method] = status[method]
                continue
            checkpoints.setdefault(task, {})[method] = checkpoint_fingerprint(task, method)
            pieces.append(Piece("eval", task, method, settings["trials"]))
    for method in checkpoints.get("duck", {}):
        pieces.append(Piece("occlusion", "duck", method, settings["occlusion_trials"]))
    for method in checkpoints.get("drum", {}):
        pieces.append(Piece("sampling", "drum", method, settings["samples"]))
    if not pieces:
        raise CliError(
            f"No trained checkpoint under {assets_dir() / 'checkpoints'} for "
            f"{', '.join(settings['tasks'])} x {', '.join(settings['methods'])}; "
            "train some first (diffcontrol train) or set $DIFFCONTROL_ASSETS."
        )
    for task, missing in not_trained.items():
        for method in missing:
            print(f"not trained: {method} on {task}", file=sys.stderr)

    moments_cache: dict[int, dict] = {}

    def moments_for(image_size: int) -> dict:
        if image_size not in moments_cache:
            moments_cache[image_size] = hover_moments(image_size, seed=10_000 + seed)
        return moments_cache[image_size]

    done: dict[Piece, dict] = {}
    started = time.time()
    bar = tqdm(
        total=sum(p.episodes for p in pieces),
        desc="reproduce",
        unit="episode",
        disable=not progress,
        position=0,
    )
    try:
        for piece in pieces:
            ckpt = checkpoints[piece.task][piece.method]
            path = _cache_path(cache, piece, seed, ckpt["fingerprint"])
            cached = None if args.fresh else _read_cache(path)
            label = f"{piece.kind} {piece.method} on {piece.task}"
            if cached is not None:
                bar.write(f"cached: {label} ({path.name})")
                cached["from_cache"] = True
                done[piece] = cached
                bar.update(piece.episodes)
                continue
            bar.set_postfix_str(label)
            t0 = time.time()
            result = _run_piece(piece, seed, args.device, progress, moments_for)
            result.update(
                cache_version=CACHE_VERSION,
                kind=piece.kind,
                task=piece.task,
                method=piece.method,
                count=piece.count,
                seed=seed,
                checkpoint=ckpt,
                wall_s=round(time.time() - t0, 2),
                finished_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            )
            _write_json(path, result)
            result["from_cache"] = False
            done[piece] = result
            bar.update(piece.episodes)
            if "metrics" in result:
                m = result["metrics"]
                bar.write(
                    f"done: {label}: success {m['success_rate']:.0%} over {m['trials']} "
                    f"trials ({result['wall_s']:.0f} s)"
                )
    finally:
        bar.close()

    command = " ".join(["python -m app.reproduce", *getattr(args, "argv", [])])
    results = _assemble(command, settings, seed, checkpoints, not_trained, done, started)
    _write_json(out / "results.json", results)
    (out / "table.md").write_text(render_table(results))
    results["figures"] = draw_figures(results, out)
    _write_json(out / "results.json", results)
    print(render_table(results))
    print(f"wrote {out / 'table.md'}, {out / 'results.json'} and {len(results['figures'])} PNGs")
    return 0


def _assemble(command, settings, seed, checkpoints, not_trained, done, started) -> dict:
    rows: dict[str, dict] = {}
    sampling: dict[str, dict] = {}
    for piece, result in done.items():
        if piece.kind == "sampling":
            sampling[piece.method] = result["sampling"]
            continue
        key = piece.task if piece.kind == "eval" else "duck_occluded"
        rows.setdefault(piece.method, {})[key] = {
            **result["metrics"],
            "wall_s": result["wall_s"],
            "from_cache": result["from_cache"],
            "finished_at": result["finished_at"],
        }
    return {
        "command": command,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "wall_s": round(time.time() - started, 1),
        "machine": _machine(),
        "git": _git(),
        "settings": {
            "trials": settings["trials"],
            "occlusion_trials": settings["occlusion_trials"],
            "samples": settings["samples"],
            "seed": seed,
            "episode_seeds": f"10000 + {seed} + i, i = 0 .. trials - 1",
            "occluded_from_step": _occlude_step(),
            "tasks": settings["tasks"],
            "methods": settings["methods"],
        },
        "checkpoints": checkpoints,
        "not_trained": not_trained,
        "results": rows,
        "drum_sampling": sampling,
        "paper": PAPER,
    }


def _occlude_step() -> int:
    from app.catalogue import PROTOCOL

    return PROTOCOL.occlude_from_step


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def render_table(results: dict) -> str:
    """Table II as markdown: one row per method, ours beside the paper's success rates."""
    s = results["settings"]
    rows = results["results"]
    tasks = s["tasks"]
    head = ["Method"]
    for task in tasks:
        head += [f"{task} success", "paper"]
    if "duck" in tasks:
        head += ["duck occluded", "paper"]
    head += [f"{task} duration (s)" for task in tasks]
    head += [f"{task} exec. gap (cm)" for task in tasks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method in s["methods"]:
        r = rows.get(method, {})
        cells = [NAMES[method]]

        def success(key: str, r=r) -> str:
            if key not in r:
                return "not trained"
            return f"{_pct(r[key]['success_rate'])} ({r[key]['trials']})"

        for task in tasks:
            cells += [success(task), _pct(PAPER[method][task])]
        if "duck" in tasks:
            cells += [success("duck_occluded"), _pct(PAPER[method]["duck_occluded"])]
        for task in tasks:
            cells.append(
                f"{r[task]['duration_mean']:.1f} ± {r[task]['duration_se']:.1f}"
                if task in r
                else "—"
            )
        for task in tasks:
            cells.append(
                f"{r[task]['execution_gap_mean']:.2f} ± {r[task]['execution_gap_se']:.2f}"
                if task in r
                else "—"
            )
        lines.append("| " + " | ".join(cells) + " |")
    commit = (results["git"].get("commit") or "unknown")[:10]
    machine = results["machine"]
    notes = [
        "",
        f"Ours: simulated UR5e, {s['trials']} trials per task and method (episode seeds "
        f"{10_000 + s['seed']} onwards; success rate with the trial count in brackets)"
        + (
            f", {s['occlusion_trials']} duck trials with the camera blocked from control step "
            f"{s['occluded_from_step']} on"
            if "duck" in tasks
            else ""
        )
        + ". Paper: real robot, 25 trials (Table II, Fig. 7). "
        "Durations are simulated seconds over all trials (failures included), mean ± se; "
        "execution gaps are over every replan, mean ± se.",
        "",
        f"`{results['command']}` at commit {commit} on {machine['platform']} "
        f"({machine['cpu_count']} CPUs), {results['date']}.",
    ]
    missing = sorted({m for task in results["not_trained"].values() for m in task})
    if missing:
        notes += ["", "Not trained: " + ", ".join(
            f"{NAMES[m]} ({', '.join(t for t, ms in results['not_trained'].items() if m in ms)})"
            for m in missing
        ) + "."]  # fmt: skip
    return "\n".join(lines + notes) + "\n"


def draw_figures(results: dict, out: Path) -> list[str]:
    """The PNGs under `out` from a results dict; returns their file names."""
    from app import figures

    methods = results["settings"]["methods"]
    rows = results["results"]
    tasks = results["settings"]["tasks"]
    written = []
    success = {t: {m: r[t]["success_rate"] for m, r in rows.items() if t in r} for t in tasks}
    if any(success.values()):
        figures.success_figure(success, PAPER, methods, NAMES, out / "success.png")
        written.append("success.png")
    gaps = {
        t: {
            m: (r[t]["execution_gap_mean"], r[t]["execution_gap_se"])
            for m, r in rows.items()
            if t in r
        }
        for t in tasks
    }
    if any(gaps.values()):
        figures.execution_gap_figure(gaps, methods, NAMES, out / "execution_gap.png")
        written.append("execution_gap.png")
    if results["drum_sampling"]:
        figures.sampling_figure(results["drum_sampling"], methods, NAMES, out / "drum_sampling.png")
        written.append("drum_sampling.png")
    occluded = {
        m: r["duck_occluded"]["success_rate"] for m, r in rows.items() if "duck_occluded" in r
    }
    if occluded:
        figures.occlusion_figure(
            occluded,
            {m: r["duck"]["success_rate"] for m, r in rows.items() if "duck" in r},
            {m: PAPER[m]["duck_occluded"] for m in methods},
            methods,
            NAMES,
            {m: r["duck_occluded"]["trials"] for m, r in rows.items() if "duck_occluded" in r},
            out / "occlusion.png",
        )
        written.append("occlusion.png")
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m app.reproduce",
        description="Regenerate Table II, the occlusion experiment and the figures from the "
        "shipped checkpoints (see docs/evaluation.md).",
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    from app.cli import CliError
    from policy.errors import PolicyError
    from scenes.errors import SceneError

    try:
        return int(run(args) or 0)
    except (CliError, PolicyError, SceneError) as exc:
        print(f"reproduce: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "reproduce: interrupted (finished pieces are cached; rerun to go on)", file=sys.stderr
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
