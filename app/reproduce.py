"""Regenerate the paper's evaluation from the shipped checkpoints, in one command.

    diffcontrol reproduce [--trials 25] [--occlusion-trials 25] [--move-trials 25]
                          [--methods ...] [--tasks ...] [--out docs/results] [--quick] [--fresh]

(`python -m app.reproduce` is the same command.) For every (task, method) with a checkpoint
under assets/checkpoints/<task>/<method>/ (or $DIFFCONTROL_ASSETS) it runs the task's
experiments (`app.catalogue.TaskInfo.experiments`), each through `app.episode.Episode` with the
task's `EvalProtocol` (the seeds and step numbers of `diffcontrol eval`):

    eval        `diffcontrol eval`: Table II's success, durations, execution gaps
    occlusion   `eval --occlude`: the camera blocked from the protocol's step on (Fig. 7 right)
    move_duck   `eval --move-duck`: the duck moved 8-12 cm to a random free spot mid-episode
    sampling    the drum sampling experiment (Fig. 8): `--samples` windows per method at the
                expert's hover pose before its first strike and after its third

It writes

    <out>/table.md        Table II: methods x experiments, each beside the paper's number
    <out>/results.json    everything, with the command line, machine, load, date and commit
    <out>/*.png           success, execution gap, drum sampling and perturbation figures
    <out>/cache/*.json    one file per finished piece, keyed by (experiment, task, method,
                          trials, seed, checkpoint fingerprint); a rerun skips those
                          (--fresh ignores them)

Methods without a checkpoint are listed as "not trained". Nothing here is tuned to the
result: the seeds, the trial counts and the perturbation steps are fixed before any rollout.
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

from app import counting
from app.catalogue import METHODS, PROTOCOL, method, task, task_names

REPO = Path(__file__).resolve().parent.parent
#: The tasks of Table II.
TASKS = tuple(t for t in task_names() if task(t).in_table)
#: Bump when a cached piece would no longer mean the same thing.
CACHE_VERSION = 1
DEFAULTS = {
    "trials": 25,
    "occlusion_trials": 25,
    "move_trials": 25,
    "samples": 10,
    "count_trials": 25,
    "held_out_trials": 25,
}
QUICK = {
    "trials": 2,
    "occlusion_trials": 2,
    "move_trials": 2,
    "samples": 4,
    "count_trials": 2,
    "held_out_trials": 2,
}
#: experiment -> the request switches of its evaluation, the setting giving its trials, and
#: its key in a method's results row (formatted with the task).
EXPERIMENTS = {
    "eval": ({}, "trials", "{task}"),
    "occlusion": ({"occlude": True}, "occlusion_trials", "{task}_occluded"),
    "move_duck": ({"move_duck": True}, "move_trials", "{task}_moved"),
    "sampling": (None, "samples", None),
    # the drum's counting experiment: count_1 .. count_5 (but 3) and held_out_1 .. held_out_5
    **counting.experiments(),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--trials", type=int, help="rollouts per (task, method) (default 25; --quick: 2)"
    )
    p.add_argument(
        "--occlusion-trials",
        type=int,
        help=f"duck rollouts per method with the camera blocked from control step "
        f"{PROTOCOL.occlude_from_step} (default 25; --quick: 2)",
    )
    p.add_argument(
        "--move-trials",
        type=int,
        help=f"duck rollouts per method with the duck moved at control step "
        f"{PROTOCOL.move_duck_at_step} (default 25; --quick: 2)",
    )
    p.add_argument(
        "--samples",
        type=int,
        help="windows sampled per method at the drum's hover pose (default 10; --quick: 4)",
    )
    p.add_argument(
        "--count-trials",
        type=int,
        help="drum rollouts per method and strike count N = 1, 2, 4, 5 (N = 3 is Table II's "
        "drum column; default 25; --quick: 2)",
    )
    p.add_argument(
        "--held-out-trials",
        type=int,
        help="drum rollouts per method and count N = 1..5 with the held-out phrasings "
        "(default 25; --quick: 2)",
    )
    p.add_argument("--no-counts", action="store_true", help="skip the drum's counting experiment")
    p.add_argument(
        "--experiments",
        nargs="+",
        metavar="KIND",
        help="run only these experiments (eval, occlusion, move_duck, sampling, count_N, "
        "held_out_N); the table and figures then hold only those",
    )
    p.add_argument("--methods", nargs="+", default=list(METHODS), metavar="METHOD")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), metavar="TASK")
    p.add_argument("--seed", type=int, default=0, help="first evaluation seed offset (default 0)")
    p.add_argument(
        "--out", help="output folder (default docs/results; --quick: docs/results/quick)"
    )
    p.add_argument("--quick", action="store_true", help="a smoke run: 2 trials of each, 4 samples")
    p.add_argument("--fresh", action="store_true", help="ignore cached pieces and redo them")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


@dataclass(frozen=True)
class Piece:
    """One cached unit of work: an evaluation, an occluded evaluation or a sampling run."""

    kind: str  # an EXPERIMENTS key
    task: str
    method: str
    count: int  # trials, or samples for "sampling"

    @property
    def episodes(self) -> int:
        """Progress-bar weight: rollouts (the sampling run replays one expert episode)."""
        return 1 if self.kind == "sampling" else self.count


def _settings(args: argparse.Namespace) -> dict:
    from app.cli import CliError

    defaults = QUICK if args.quick else DEFAULTS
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
    out["no_counts"] = bool(getattr(args, "no_counts", False))
    kinds = getattr(args, "experiments", None)
    bad = [k for k in kinds or () if k not in EXPERIMENTS]
    if bad:
        raise CliError(
            f"Unknown experiment(s) {', '.join(bad)}; expected {', '.join(EXPERIMENTS)}."
        )
    out["experiments"] = list(kinds) if kinds else list(EXPERIMENTS)
    out["methods"] = [m for m in METHODS if m in args.methods]
    out["tasks"] = [t for t in TASKS if t in args.tasks]
    default_out = REPO / "docs" / "results" / ("quick" if args.quick else "")
    out["out"] = Path(args.out) if args.out else default_out
    return out


def checkpoint_fingerprint(task: str, method: str) -> dict:
    """What identifies a checkpoint's weights: config.json's saved_at and training_steps, and
    whatever else the method declares decides its windows (`MethodSpec.checkpoint_identity`:
    BID's weak model, since its forward contrast is on exactly when that is there)."""
    from app.checkpoints import checkpoint_dir
    from policy.checkpoint import read_checkpoint_config
    from policy.registry import method_spec

    path = checkpoint_dir(task, method)
    meta = read_checkpoint_config(path)
    key = f"{meta.get('saved_at')}|{meta.get('training_steps')}"
    weights = path / "model.safetensors"
    out = {
        "path": str(path),
        "saved_at": meta.get("saved_at"),
        "training_steps": meta.get("training_steps"),
        "dataset_fingerprint": meta.get("dataset_fingerprint"),
        "weights_dtype": meta.get("weights_dtype"),
        "weights_bytes": weights.stat().st_size if weights.exists() else None,
    }
    entries, extra_key = method_spec(method).checkpoint_identity(path)
    out.update(entries)
    key += extra_key
    out["fingerprint"] = hashlib.sha1(key.encode()).hexdigest()[:12]
    return out


def _cache_path(cache: Path, piece: Piece, seed: int, fingerprint: str) -> Path:
    # Held-out phrasings reach the policy through grounding (app.instructions.grounding, on
    # by default since 2026-12-24): a piece cached before means another thing, so their names
    # differ. Training phrasings are read as themselves, so those pieces stand.
    switches = EXPERIMENTS[piece.kind][0] or {}
    read = "-grounded" if switches.get("held_out") else ""
    return cache / (
        f"{piece.kind}-{piece.task}-{piece.method}-n{piece.count}-s{seed}{read}-{fingerprint}.json"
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


def hover_moments(
    image_size: int,
    seed: int | None = None,
    window: int | None = None,
    horizon: int | None = None,
) -> dict:
    """Replay the drum expert for one episode and return its two hover moments, with
    windows of `window` actions cut `horizon` apart (default: the task's W and h; a policy's
    own where it has others, as the drum's W = 24 diffusion policies do).

    "before": the step at which the expert issues its first strike (the arm still hovers);
    "after": the first step of its rest after the third strike. For each: the observation,
    the episode's instruction, the previous window in the training convention (the expert's
    actions [t - h, t - h + W), the window a policy executing h per call generated h steps
    earlier, padded at the episode's ends as `policy.dataset.WindowDataset` pads), the
    expert's own next window actions[t : t + W], and the drum head's height.
    """
    import numpy as np
    import torch

    from app.episode import Episode, ExpertDriver
    from policy.dataset import WindowDataset

    seed = PROTOCOL.seed_offset if seed is None else seed
    drum = task("drum")
    env = drum.make_env(image_size=image_size)
    driver = ExpertDriver()
    observations, actions, phases = [], [], []

    def record(event) -> None:
        if event.action is not None:
            actions.append(event.action)
            phases.append(driver.expert.phase)
        observations.append(event.obs)

    try:
        # Every frame rendered: the moments' observations are read from the record.
        episode = Episode(env, driver, seed, observer=record, render_every_step=True)
        result = episode.run()
        info = episode.info
        head_z = float(info["target_pos"][2])
        instruction = episode.instruction
    finally:
        env.close()
    if not result.success:
        raise RuntimeError(f"The drum expert failed on seed {seed} ({result.failure}).")
    actions = np.asarray(actions)
    steps = {
        "before": phases.index("strike"),
        "after": phases.index("rest"),
    }
    cfg = env.unwrapped.config
    windows = WindowDataset(
        actions, [len(actions)], window or cfg.window, horizon or cfg.execution_horizon
    )
    out = {}
    for name, t in steps.items():
        batch = windows.batch(torch.tensor([t]))
        out[name] = {
            "step": t,
            "obs": observations[t],
            "prev_window": batch["prev_action"][0].numpy(),
            "expert_window": batch["action"][0].numpy(),
            "hover_z": float(observations[t]["ee_pose"][2]),
        }
    return {"moments": out, "head_z": head_z, "instruction": instruction, "seed": seed}


MOMENT_LABELS = {"before": "before 1st strike", "after": "after 3rd strike"}
#: Bump when a cached sampling piece would no longer hold what the figure draws (2: a picking
#: method's decisions, BID's candidates and kept windows, are recorded).
SAMPLING_VERSION = 2


def drum_sampling(executor, moments: dict, num_samples: int, seed: int) -> dict:
    """`num_samples` windows per moment from `executor`, conditioned (if it reads history) on
    the expert's previous window. z is reported in cm above the drum head; a sample "strikes"
    if its z goes below half way between the hover height and the head.

    For a method that picks its window among candidates (BID: each sample is one decision, the
    window it executes out of its N candidates; its sampler's `last_decision`), a moment also
    gets "decision": the first decision's candidates ranked (the executed one first, then the
    other kept ones), how many were kept, and over all the decisions the share of candidates,
    of kept candidates and of executed windows that strike."""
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
        decision = _decision_record(executor, z, head, threshold)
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
        if decision is not None:
            out[name]["decision"] = decision
    return out


def stale_sampling(piece, cached: dict) -> bool:
    """Whether a cached piece is a sampling run recorded before the figure drew what it draws
    now (`SAMPLING_VERSION`): it is redone."""
    return piece.kind == "sampling" and cached.get("sampling_version", 1) != SAMPLING_VERSION


def _decision_record(executor, z_cm, head: float, threshold: float) -> dict | None:
    """What a picking sampler's last call (one decision per sample) chose among, or None for a
    method that does not pick. `z_cm`: (S, W) the executed windows' z, to check against."""
    import numpy as np

    decision = getattr(executor.sampler, "last_decision", None)
    if decision is None or decision.candidates.shape[0] != len(z_cm):
        return None
    order = decision.order.cpu().numpy()
    cand = (decision.candidates[..., 2].cpu().numpy() - head) * 100.0  # (S, N, W)
    ranked = np.take_along_axis(cand, order[:, :, None], axis=1)
    if not np.allclose(ranked[:, 0], z_cm, atol=1e-4):
        raise RuntimeError("The sampler's last decision is not that of the sampled windows.")
    kept = int(decision.kept.shape[1])
    strikes = ranked.min(axis=2) < threshold  # (S, N)
    return {
        "candidates_z_cm": ranked[0].round(3).tolist(),
        "candidates": int(ranked.shape[1]),
        "kept": kept,
        "decisions": int(ranked.shape[0]),
        "weak_model": decision.weak is not None,
        "candidate_strike_fraction": float(strikes.mean()),
        "kept_strike_fraction": float(strikes[:, :kept].mean()),
        "executed_strike_fraction": float(strikes[:, 0].mean()),
    }


# ---- running the pieces -----------------------------------------------------------------


def _run_piece(piece: Piece, seed: int, device: str, progress: bool, moments_for) -> dict:
    from app.catalogue import EvalRequest
    from app.checkpoints import load_executor
    from app.rollout import evaluate_task

    executor = load_executor(piece.task, piece.method, device=device, seed=seed)
    if piece.kind == "sampling":
        cfg = executor.config
        moments = moments_for(cfg.image_size or 96, cfg.window, cfg.execution_horizon)
        return {
            "sampling": drum_sampling(executor, moments, piece.count, seed),
            "sampling_version": SAMPLING_VERSION,
        }
    switches = EXPERIMENTS[piece.kind][0]
    request = EvalRequest(trials=piece.count, seed=seed, progress=progress, **switches)
    return {"metrics": evaluate_task(executor, piece.task, request)}


def _plan(settings: dict) -> tuple[dict, dict, list[Piece]]:
    """(checkpoints, not_trained, pieces): every experiment of every trained (task, method)."""
    from app.checkpoints import available_methods

    not_trained: dict[str, dict[str, str]] = {}
    checkpoints: dict[str, dict[str, dict]] = {}
    pieces: list[Piece] = []
    for name in settings["tasks"]:
        status = available_methods(name)
        for m in settings["methods"]:
            if status[m] is not None:
                not_trained.setdefault(name, {})[m] = status[m]
                continue
            checkpoints.setdefault(name, {})[m] = checkpoint_fingerprint(name, m)
    # Experiment by experiment (all plain evaluations first), so a partial run fills Table II.
    for kind, (_, count_key, _) in EXPERIMENTS.items():
        for name in settings["tasks"]:
            family = "counts" if kind in counting.KINDS else kind
            if family not in task(name).experiments:
                continue
            if settings["no_counts"] and family == "counts":
                continue
            if kind not in settings["experiments"]:
                continue
            for m in checkpoints.get(name, {}):
                pieces.append(Piece(kind, name, m, settings[count_key]))
    return checkpoints, not_trained, pieces


def run(args: argparse.Namespace) -> int:
    from app.cli import CliError

    settings = _settings(args)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch
    from tqdm.auto import tqdm

    from app.checkpoints import assets_dir
    from policy.train import resolve_device

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    resolve_device(args.device)
    out: Path = settings["out"]
    cache = out / "cache"
    seed = args.seed
    progress = not args.no_progress

    checkpoints, not_trained, pieces = _plan(settings)
    if not pieces:
        raise CliError(
            f"No trained checkpoint under {assets_dir() / 'checkpoints'} for "
            f"{', '.join(settings['tasks'])} x {', '.join(settings['methods'])}; "
            "train some first (diffcontrol train) or set $DIFFCONTROL_ASSETS."
        )
    for name, missing in not_trained.items():
        for m in missing:
            print(f"not trained: {m} on {name}", file=sys.stderr)

    moments_cache: dict[tuple[int, int, int], dict] = {}

    def moments_for(image_size: int, window: int, horizon: int) -> dict:
        key = (image_size, window, horizon)
        if key not in moments_cache:
            moments_cache[key] = hover_moments(
                image_size, seed=PROTOCOL.seed_offset + seed, window=window, horizon=horizon
            )
        return moments_cache[key]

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
            if cached is not None and stale_sampling(piece, cached):
                cached = None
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
    except KeyboardInterrupt:
        bar.write("finished pieces are cached; run the same command again to go on")
        raise
    finally:
        bar.close()

    command = " ".join(["diffcontrol reproduce", *getattr(args, "argv", [])])
    results = _assemble(command, settings, seed, checkpoints, not_trained, done, started)
    _write_json(out / "results.json", results)
    (out / "table.md").write_text(render_table(results))
    counts_table = counting.render_table(results, {m: method(m).label for m in METHODS})
    if counts_table:
        (out / "counts.md").write_text(counts_table)
    results["figures"] = draw_figures(results, out)
    _write_json(out / "results.json", results)
    print(render_table(results))
    if counts_table:
        print(counts_table)
    print(f"wrote {out / 'table.md'}, {out / 'results.json'} and {len(results['figures'])} PNGs")
    return 0


def _assemble(command, settings, seed, checkpoints, not_trained, done, started) -> dict:
    from app.metadata import run_metadata

    rows: dict[str, dict] = {}
    sampling: dict[str, dict] = {}
    for piece, result in done.items():
        if piece.kind == "sampling":
            sampling[piece.method] = result["sampling"]
            continue
        key = EXPERIMENTS[piece.kind][2].format(task=piece.task)
        rows.setdefault(piece.method, {})[key] = {
            **result["metrics"],
            "wall_s": result["wall_s"],
            "from_cache": result["from_cache"],
            "finished_at": result["finished_at"],
        }
    return {
        **run_metadata(command),
        "wall_s": round(time.time() - started, 1),
        "settings": {
            **{k: settings[k] for k in DEFAULTS},
            "seed": seed,
            "episode_seeds": f"{PROTOCOL.seed_offset} + {seed} + i, i = 0 .. trials - 1",
            "occluded_from_step": PROTOCOL.occlude_from_step,
            "duck_moved_at_step": PROTOCOL.move_duck_at_step,
            "duck_move_cm": list(PROTOCOL.move_duck_offset_cm),
            "tasks": settings["tasks"],
            "methods": settings["methods"],
        },
        "checkpoints": checkpoints,
        "not_trained": not_trained,
        "results": rows,
        "drum_sampling": sampling,
        "paper": {m: method(m).paper for m in settings["methods"]},
    }


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _columns(tasks: list[str]) -> list[tuple[str, str]]:
    """(results key, header) of the success columns: each task, then its perturbed runs."""
    cols = [(t, f"{t} success") for t in tasks]
    for t in tasks:
        if "occlusion" in task(t).experiments:
            cols.append((f"{t}_occluded", f"{t} occluded"))
        if "move_duck" in task(t).experiments:
            cols.append((f"{t}_moved", f"{t} moved"))
    return cols


def render_table(results: dict) -> str:
    """Table II as markdown: one row per method, ours beside the paper's success rates."""
    s = results["settings"]
    rows = results["results"]
    tasks = s["tasks"]
    paper = results["paper"]
    columns = _columns(tasks)
    head = ["Method"]
    for _, title in columns:
        head += [title, "paper"]
    head += [f"{t} duration (s)" for t in tasks]
    head += [f"{t} exec. gap (cm)" for t in tasks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in s["methods"]:
        r = rows.get(m, {})
        cells = [method(m).label]
        for key, _ in columns:
            cells.append(
                f"{_pct(r[key]['success_rate'])} ({r[key]['trials']})"
                if key in r
                else "not trained"
            )
            cells.append(_pct(paper[m][key]) if key in paper.get(m, {}) else "—")
        for t in tasks:
            cells.append(
                f"{r[t]['duration_mean']:.1f} ± {r[t]['duration_se']:.1f}" if t in r else "—"
            )
        for t in tasks:
            cells.append(
                f"{r[t]['execution_gap_mean']:.2f} ± {r[t]['execution_gap_se']:.2f}"
                if t in r
                else "—"
            )
        lines.append("| " + " | ".join(cells) + " |")
    commit = (results["git"].get("commit") or "unknown")[:10]
    machine = results["machine"]
    load = machine.get("load_average")
    perturbed = []
    if any(k.endswith("_occluded") for k, _ in columns):
        perturbed.append(
            f"{s['occlusion_trials']} duck trials with the camera blocked from control step "
            f"{s['occluded_from_step']} on"
        )
    if any(k.endswith("_moved") for k, _ in columns):
        low, high = s.get("duck_move_cm", PROTOCOL.move_duck_offset_cm)
        perturbed.append(
            f"{s['move_trials']} duck trials with the duck moved {low:g}-{high:g} cm to a "
            f"random free spot at control step {s['duck_moved_at_step']}"
        )
    notes = [
        "",
        f"Ours: simulated UR5e, {s['trials']} trials per task and method (episode seeds "
        f"{PROTOCOL.seed_offset + s['seed']} onwards; success rate with the trial count in "
        "brackets)"
        + "".join(f", {p}" for p in perturbed)
        + ". Paper: real robot, 25 trials (Table II, Fig. 7); it has no moved-duck number. "
        "Durations are simulated seconds over all trials (failures included), mean ± se; "
        "execution gaps (last executed action of a window to the first of the next) are over "
        "every replan, mean ± se.",
        "",
        f"`{results['command']}` at commit {commit} on {machine['platform']} "
        f"({machine['cpu_count']} CPUs"
        + (f", load average {load[0]:.1f} at the end" if load else "")
        + f"), {results['date']}.",
    ]
    missing = sorted({m for t in results["not_trained"].values() for m in t})
    if missing:
        notes += ["", "Not trained: " + ", ".join(
            f"{method(m).label} ({', '.join(t for t, ms in results['not_trained'].items() if m in ms)})"
            for m in missing
        ) + "."]  # fmt: skip
    return "\n".join(lines + notes) + "\n"


def draw_figures(results: dict, out: Path) -> list[str]:
    """The PNGs under `out` from a results dict; returns their file names."""
    from app import figures

    methods = results["settings"]["methods"]
    rows = results["results"]
    tasks = results["settings"]["tasks"]
    paper = results["paper"]
    written = []
    success = {t: {m: r[t]["success_rate"] for m, r in rows.items() if t in r} for t in tasks}
    if any(success.values()):
        figures.success_figure(success, paper, methods, out / "success.png")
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
        figures.execution_gap_figure(gaps, methods, out / "execution_gap.png")
        written.append("execution_gap.png")
    if results["drum_sampling"]:
        figures.sampling_figure(results["drum_sampling"], methods, out / "drum_sampling.png")
        written.append("drum_sampling.png")
    counted = counting.methods_in(results)
    if counted:
        figures.count_figure(
            counting.figure_data(results),
            counted,
            {"trained": results["settings"]["count_trials"],
             "held_out": results["settings"]["held_out_trials"]},
            out / "counts.png",
        )  # fmt: skip
        written.append("counts.png")
    for key, name, title in (
        ("duck_occluded", "occlusion.png", "with the camera blocked mid-episode"),
        ("duck_moved", "duck_moved.png", "with the duck moved mid-episode"),
    ):
        perturbed = {m: r[key] for m, r in rows.items() if key in r}
        if not perturbed:
            continue
        figures.perturbation_figure(
            {m: v["success_rate"] for m, v in perturbed.items()},
            {m: r["duck"]["success_rate"] for m, r in rows.items() if "duck" in r},
            {m: paper[m][key] for m in methods if key in paper.get(m, {})},
            methods,
            {m: v["trials"] for m, v in perturbed.items()},
            title,
            out / name,
        )
        written.append(name)
    return written


def main(argv: list[str] | None = None) -> int:
    """`python -m app.reproduce ...`: the same as `diffcontrol reproduce ...`."""
    from app.cli import main as cli_main

    return cli_main(["reproduce", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
