"""`diffcontrol train`: train a method on a task's dataset, resumably.

Diff-Control trains in two stages: the base Diffusion Policy first (into OUT/base, or from
--base), then the transition model on the frozen base (into OUT). Rerunning an interrupted
command resumes each stage from its last checkpoint.
"""

from __future__ import annotations

import argparse

from app.catalogue import method_names, task, task_names
from app.cli import CliError, seed_type


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--method", required=True, choices=method_names())
    p.add_argument(
        "--data",
        help="zarr dataset from `diffcontrol collect` (simulated tasks; the cosine toy "
        "generates its own)",
    )
    p.add_argument("--out", required=True, help="checkpoint directory to write (and resume)")
    p.add_argument(
        "--base",
        help="diff_control only: a trained diffusion_policy checkpoint to "
        "build on (default: train one into OUT/base first)",
    )
    p.add_argument(
        "--init-from",
        metavar="DIR",
        help="start from this trained checkpoint's weights, with a fresh optimiser and "
        "learning-rate schedule (a fine-tune; config.json records it): diffusion_policy from a "
        "Diffusion Policy, diff_control with --base from a Diff-Control's transition model "
        "(built on the same base unless --init-transition-only) instead of the base's copy. "
        "The temporal U-Net's weights do not depend on W, so --window may differ from the "
        "checkpoint's",
    )
    p.add_argument(
        "--init-transition-only",
        action="store_true",
        help="with diff_control --init-from: take only the transition model from DIR and put "
        "it on --base, whose frozen weights may differ from DIR's base (e.g. a fine-tuned or "
        "longer-window base)",
    )
    p.add_argument(
        "--blind-transition-prob",
        type=float,
        help="diff_control only: share of the transition model's training windows shown the "
        "blocked view (default: the task's preset; 0 trains as the paper does)",
    )
    p.add_argument(
        "--transition-when",
        choices=("always", "blocked"),
        help="diff_control only: condition every window on the previous one (always, the "
        "paper's and the default) or only windows whose frame is the blocked view, the others "
        "from the base alone (blocked; the data's recorded blocked frames give the view the "
        "policy compares its frames with; docs/baselines.md)",
    )
    p.add_argument(
        "--window",
        type=int,
        help="windows of W actions instead of the task's (scenes/config.py): divisible by 4 and "
        "at least the execution horizon; the checkpoint's config records it, and evaluation "
        "and the demo read it from there (Diff-Control on a --base needs the base's W)",
    )
    p.add_argument(
        "--execution-horizon",
        type=int,
        metavar="H",
        help="robot tasks: the execution horizon h instead of the task's (scenes/config.py): "
        "the actions executed per window, and the offset of the previous window that "
        "Diff-Control's transition model conditions on; 1 <= h <= W; the checkpoint's config "
        "records it (Diff-Control on a --base defaults to the base's)",
    )
    p.add_argument(
        "--target-weight",
        type=float,
        metavar="W",
        help="diffusion_policy (or diff_control's first stage): weight of an auxiliary loss "
        "in which a linear head on the image features regresses where the task's target is "
        "(the data's target_pos: the duck, the drum), on the frames that see (default 0, "
        "Chi et al.'s training; docs/baselines.md)",
    )
    p.add_argument(
        "--prev-noise",
        type=float,
        metavar="STD",
        help="diff_control only: standard deviation of the noise added to the transition "
        "model's training previous windows, in normalised units (default: the task's preset; "
        "0 trains as the paper does)",
    )
    p.add_argument(
        "--lang-noise",
        type=float,
        metavar="STD",
        help="diff_control only: standard deviation of the noise added to each value of the "
        "instruction's sentence embedding while the transition model trains (then scaled back "
        "to unit length) (default: the task's preset; 0 trains as the paper does)",
    )
    p.add_argument(
        "--own-language",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="diff_control only: the transition model reads the instruction through a "
        "trainable language projection of its own, started as a copy of the base's frozen one "
        "(default: the task's preset; off trains as the paper does; evaluate without --fast)",
    )
    p.add_argument(
        "--paraphrase-weight",
        type=float,
        metavar="W",
        help="diff_control with --own-language and --resample-phrasings: weight of a loss that "
        "asks the transition model's language projection to read two phrasings of the same "
        "meaning alike (default: the task's preset, 0)",
    )
    p.add_argument(
        "--align-previous",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="diff_control only: the transition model also reads the previous window moved h "
        "steps earlier, so the actions it shares with the next window line up in time "
        "(default: the task's preset; --no-align-previous reads it as the paper does; "
        "docs/baselines.md)",
    )
    p.add_argument(
        "--own-prev-from",
        metavar="DIR",
        help="diff_control only: a trained Diff-Control checkpoint (same task, W and h) that "
        "samples, once before training, the previous window each training window would get "
        "in its closed loop: its window h steps earlier, from that step's recorded "
        "observation and previous window (docs/baselines.md, own previous windows)",
    )
    p.add_argument(
        "--own-prev-prob",
        type=float,
        metavar="P",
        help="with --own-prev-from: share of training windows given that sampled previous "
        "window instead of the recorded one (default 0.5)",
    )
    p.add_argument(
        "--steps",
        type=int,
        help="optimiser steps (default: the task's preset; for diff_control, both stages)",
    )
    p.add_argument("--batch-size", type=int, help="windows per step (default: the preset's)")
    p.add_argument(
        "--lr",
        type=float,
        help="peak learning rate (default: the preset's; for diff_control, both stages)",
    )
    p.add_argument(
        "--episodes", type=int, default=200, help="cosine only: trajectories to generate"
    )
    p.add_argument(
        "--data-episodes",
        type=episode_range_type,
        metavar="A-B",
        help="robot tasks: train on episodes A to B of --data only (0-based, inclusive), e.g. "
        "Diff-Control's transition model on demonstrations its --base never saw "
        "(docs/baselines.md); config.json records it",
    )
    p.add_argument(
        "--resample-phrasings",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="drum only: draw each training window's instruction afresh from the training "
        "phrasings of its count, the recorded ones and more "
        "(scenes.drum_instructions.paraphrases), instead of its episode's recorded one "
        "(default: the preset's; for diff_control without --base, both stages)",
    )
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the checkpoint in a non-empty --out that is not this run's, or restart a "
        "run there from step 0 instead of resuming it",
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument(
        "--keep-step",
        type=int,
        action="append",
        default=[],
        metavar="N",
        help="also keep step N's checkpoint in OUT/step_N (diff_control: in OUT/base/step_N, "
        "the base's), e.g. BID's weak model; repeatable",
    )
    p.add_argument("--half", action="store_true", help="store float16 weights (half the size)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def episode_range_type(text: str) -> tuple[int, int]:
    """argparse type of --data-episodes: "100-299" -> (100, 299)."""
    first, sep, last = text.partition("-")
    try:
        if not sep:
            raise ValueError
        a, b = int(first), int(last)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"should be a range of episodes such as 0-99 (first-last, inclusive); got {text!r}"
        ) from None
    if a < 0 or b < a:
        raise argparse.ArgumentTypeError(
            f"should run from a first episode >= 0 to a last one no smaller; got {text!r}"
        )
    return a, b


def _with_windows(config, dataset, window: int | None, horizon: int | None):
    """`config` and `dataset` with windows of `window` actions and execution horizon
    `horizon` (either None: the task's), checked together."""
    import dataclasses

    window = config.window if window is None else window
    horizon = config.execution_horizon if horizon is None else horizon
    if window < 4 or window % 4:
        raise CliError(f"--window should be a positive multiple of 4. Got {window}.")
    if not 1 <= horizon <= window:
        raise CliError(
            f"The execution horizon should be between 1 and the window ({window}). Got {horizon}."
        )
    # windows and previous windows are cut at batch time (policy.dataset.WindowDataset)
    dataset.window, dataset.execution_horizon = window, horizon
    return dataclasses.replace(config, window=window, execution_horizon=horizon), dataset


def run(args: argparse.Namespace) -> int:
    import dataclasses
    from pathlib import Path

    from app.datasets import build_dataset
    from app.presets import preset
    from policy.checkpoint import load_checkpoint
    from policy.diff_control import DiffControlPolicy
    from policy.registry import build_policy, method_spec
    from policy.train import distributed_context, resolve_device, seed_everything, train

    if not method_spec(args.method).trainable:  # its own reason (e.g. a training-free decoder)
        raise CliError(method_spec(args.method).not_trainable)
    try:
        preset(args.task, args.method)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if task(args.task).simulated and not args.data:
        raise CliError(
            f"--data is required for task {args.task!r} (make one with `diffcontrol collect`)."
        )
    for flag, value in (
        ("--window", args.window),
        ("--execution-horizon", args.execution_horizon),
        ("--data-episodes", args.data_episodes),
    ):
        if value is not None and not task(args.task).simulated:
            raise CliError(f"{flag} applies to the robot tasks (drum, duck), not the cosine toy.")
    if args.base and args.method != "diff_control":
        raise CliError("--base only applies to --method diff_control.")
    if args.init_from and args.method not in ("diff_control", "diffusion_policy"):
        raise CliError("--init-from applies to --method diffusion_policy or diff_control.")
    if args.init_from and args.method == "diff_control" and not args.base:
        raise CliError(
            "--init-from with --method diff_control needs --base (the base the transition "
            "model goes on)."
        )
    if args.init_transition_only and not (args.init_from and args.method == "diff_control"):
        raise CliError("--init-transition-only goes with --method diff_control --init-from DIR.")
    if args.blind_transition_prob is not None and args.method != "diff_control":
        raise CliError("--blind-transition-prob only applies to --method diff_control.")
    if args.transition_when is not None and args.method != "diff_control":
        raise CliError("--transition-when only applies to --method diff_control.")
    if args.blind_transition_prob is not None and not 0 <= args.blind_transition_prob < 1:
        raise CliError(
            f"--blind-transition-prob should be in [0, 1). Got {args.blind_transition_prob}."
        )
    if args.target_weight is not None:
        if args.method not in ("diffusion_policy", "diff_control"):
            raise CliError("--target-weight applies to --method diffusion_policy or diff_control.")
        if args.method == "diff_control" and args.base:
            raise CliError(
                "--target-weight trains a base: with --base the base is already trained (pass "
                "it when training the base, or drop --base)."
            )
    if args.prev_noise is not None and args.method != "diff_control":
        raise CliError("--prev-noise only applies to --method diff_control.")
    if args.prev_noise is not None and not 0 <= args.prev_noise < 1:
        raise CliError(f"--prev-noise should be in [0, 1). Got {args.prev_noise}.")
    if args.lang_noise is not None and args.method != "diff_control":
        raise CliError("--lang-noise only applies to --method diff_control.")
    if args.lang_noise is not None and not 0 <= args.lang_noise < 1:
        raise CliError(f"--lang-noise should be in [0, 1). Got {args.lang_noise}.")
    if args.align_previous is not None and args.method != "diff_control":
        raise CliError("--align-previous only applies to --method diff_control.")
    if args.own_language is not None and args.method != "diff_control":
        raise CliError("--own-language only applies to --method diff_control.")
    if args.paraphrase_weight is not None and not args.paraphrase_weight >= 0:
        raise CliError(f"--paraphrase-weight should be 0 or more. Got {args.paraphrase_weight}.")
    if (args.own_prev_from or args.own_prev_prob is not None) and args.method != "diff_control":
        raise CliError("--own-prev-from and --own-prev-prob only apply to --method diff_control.")
    if args.own_prev_prob is not None and not args.own_prev_from:
        raise CliError("--own-prev-prob needs --own-prev-from (the checkpoint that samples them).")
    if args.own_prev_prob is not None and not 0 < args.own_prev_prob <= 1:
        raise CliError(f"--own-prev-prob should be in (0, 1]. Got {args.own_prev_prob}.")
    if args.resample_phrasings and args.task != "drum":
        raise CliError(
            "--resample-phrasings applies to the drum task only (it has the paraphrase sets)."
        )
    device = resolve_device(args.device)
    rank, _ = distributed_context(device)
    out = Path(args.out)
    train_cfg = _train_config(args)
    seed_everything(args.seed)  # before any policy is built: its initial weights too
    config, dataset = build_dataset(
        args.task,
        args.method,
        args.data,
        episodes=args.episodes,
        seed=args.seed,
        episode_range=args.data_episodes,
        resample_phrasings=args.resample_phrasings,
    )
    if args.window is not None or args.execution_horizon is not None:
        config, dataset = _with_windows(config, dataset, args.window, args.execution_horizon)
    if args.target_weight is not None:  # DiffusionOptions checks the value, the policy the camera
        options = dataclasses.replace(config.method_options, target_weight=args.target_weight)
        config = dataclasses.replace(config, method_options=options)
    # What the training windows were prepared with for a blocked camera (config.json).
    augment = dataset.augment
    data_meta = {"occlusion_augment": augment.describe() if augment is not None else None}
    if args.data_episodes is not None:
        data_meta["data_episodes"] = list(args.data_episodes)
    if dataset.occluded is not None:
        data_meta["recorded_blocked_fraction"] = round(float(dataset.occluded.float().mean()), 4)
    if dataset.lang_bank is not None:  # instructions drawn from their meaning's phrasings
        data_meta["resampled_phrasings"] = len(dataset.lang_bank)

    def fit(policy):
        policy.fit_normalizers(
            dataset.action.numpy(), None if dataset.state is None else dataset.state.numpy()
        )
        return policy

    if args.method == "diff_control":
        if args.base:
            base = load_checkpoint(args.base, method="diffusion_policy", task=args.task)
            if base.config.window != config.window:
                raise CliError(
                    f"The base at {args.base} has windows of {base.config.window} actions, this "
                    f"run {config.window}: pass --window {base.config.window} (or train a new "
                    "base)."
                )
            if args.execution_horizon is None:  # the base's, so training matches what it says
                h = base.config.execution_horizon
                config, dataset = _with_windows(config, dataset, None, h)
        else:
            base_cfg = config.for_method("diffusion_policy")
            base = fit(build_policy(base_cfg))
            _say(rank, f"stage 1/2: base diffusion policy -> {out / 'base'}")
            train(
                base,
                dataset,
                dataclasses.replace(train_cfg, keep_steps=tuple(args.keep_step)),
                out / "base",
                device,
                progress=not args.no_progress,
                overwrite=args.overwrite,
                extra_meta=data_meta,
            )
        from app.presets import transition_options

        options = transition_options(args.task)
        if args.blind_transition_prob is not None:
            options["blind_transition_prob"] = args.blind_transition_prob
        if args.prev_noise is not None:
            options["prev_noise"] = args.prev_noise
        if args.lang_noise is not None:
            options["lang_noise"] = args.lang_noise
        if args.align_previous is not None:
            options["align_previous"] = args.align_previous
        if args.own_language is not None:
            options["own_language"] = args.own_language
        if args.paraphrase_weight is not None:
            options["paraphrase_weight"] = args.paraphrase_weight
        if args.transition_when is not None:
            options["transition_when"] = args.transition_when
        if options.get("paraphrase_weight", 0) > 0:
            if getattr(dataset, "lang_bank", None) is None:
                raise CliError(
                    "--paraphrase-weight needs phrasings to pair: add --resample-phrasings."
                )
            dataset.paraphrase_pairs = True
        from policy.errors import ConfigError

        # the transition model is trained, and evaluated, with the offset this run's windows
        # are cut with (the aligned previous window is moved by it)
        try:
            policy = DiffControlPolicy.from_base(
                base.cpu(), execution_horizon=config.execution_horizon, **options
            )
        except ConfigError as exc:
            raise CliError(str(exc)) from None
        meta = {"base_checkpoint": str(args.base or out / "base"), **data_meta}
        if args.init_from:
            meta["init_from"] = _start_from(
                policy, args.init_from, args.task, transition_only=args.init_transition_only
            )
        if policy.options.transition_when == "blocked":
            meta["blocked_view"] = _set_blocked_view(policy, dataset, args.data)
        _say(rank, f"stage 2/2: transition model on the frozen base -> {out}")
        if args.own_prev_from:
            meta["own_previous"] = _use_own_previous(args, dataset, device, rank)
        meta["image_features_cached"] = _cache_frozen_features(
            policy, dataset, rank, progress=not args.no_progress
        )
        row = preset(args.task, args.method)
        if row.transition_steps is not None and args.steps is None:  # --steps sets both
            train_cfg = dataclasses.replace(train_cfg, steps=row.transition_steps)
        if row.transition_lr is not None and args.lr is None:  # so does --lr
            train_cfg = dataclasses.replace(train_cfg, lr=row.transition_lr)
    else:
        policy = fit(build_policy(config))
        meta = dict(data_meta)
        if args.init_from:
            meta["init_from"] = _start_diffusion_from(policy, args.init_from, args.task)
    if args.method != "diff_control":
        train_cfg = dataclasses.replace(train_cfg, keep_steps=tuple(args.keep_step))
    summary = train(
        policy,
        dataset,
        train_cfg,
        out,
        device,
        progress=not args.no_progress,
        extra_meta=meta,
        overwrite=args.overwrite,
    )
    _say(rank, f"done: {summary['step']} steps, loss {summary['loss']:.4f}, checkpoint {out}")
    return 0


def _load_source(directory: str, method: str, task_name: str):
    from policy.checkpoint import load_checkpoint
    from policy.errors import PolicyError

    try:
        return load_checkpoint(directory, method=method, task=task_name)
    except PolicyError as exc:
        raise CliError(f"--init-from: {exc}") from None


def _source_meta(source, directory: str, policy) -> dict:
    meta = {"checkpoint": str(directory),
            "training_steps": source.checkpoint_meta.get("training_steps")}  # fmt: skip
    if source.config.window != policy.config.window:  # the U-Net's weights carried over
        meta["window"] = source.config.window
    if isinstance(source.checkpoint_meta.get("init_from"), dict):
        # the source's own start, so a chain of fine-tunes keeps its first checkpoint's W
        meta["init_from"] = source.checkpoint_meta["init_from"]
    return meta


def _same_shapes(theirs: dict, mine: dict) -> bool:
    return set(theirs) == set(mine) and all(theirs[k].shape == mine[k].shape for k in mine)


def _start_diffusion_from(policy, directory: str, task_name: str) -> dict:
    """Load a trained Diffusion Policy's weights into `policy` (a fine-tune; W may differ,
    the normalisers are this run's data's); refuses one of another architecture."""
    source = _load_source(directory, "diffusion_policy", task_name)
    theirs, mine = source.state_dict(), policy.state_dict()
    # a target head (--target-weight) that DIR has not starts fresh; the rest must match
    fresh = {k for k in mine if k.startswith("target_head.") and k not in theirs}
    theirs = {**theirs, **{k: mine[k] for k in fresh}}
    if not _same_shapes(theirs, mine):
        raise CliError(f"--init-from: {directory} is a Diffusion Policy of another architecture.")
    keep = {k: v for k, v in mine.items() if "normalizer" in k}  # fitted on this run's data
    policy.load_state_dict({**theirs, **keep})
    meta = _source_meta(source, directory, policy)
    if fresh:
        meta["fresh_target_head"] = True
    return meta


def _start_from(policy, directory: str, task_name: str, transition_only: bool = False) -> dict:
    """Load a trained Diff-Control's weights into `policy` (built on its --base); refuses a
    checkpoint of another shape, or, unless `transition_only`, one whose frozen base is not
    that base. W and h may differ from the checkpoint's (the weights do not depend on them)."""
    import torch

    source = _load_source(directory, "diff_control", task_name)
    theirs = source.state_dict()
    mine = policy.state_dict()
    # A transition model without a language projection of its own starts this run's (a copy
    # of the base's, as from_base made it) from where the base's reading is.
    own = {k for k in mine if k.startswith("transition.lang.")}
    if own and not own & set(theirs):
        theirs = {**theirs, **{k: mine[k] for k in own}}
    # the blocked view of a gated run is set from this run's data afterwards (_set_blocked_view)
    theirs = {k: v for k, v in theirs.items() if k != "blocked_view"}
    if "blocked_view" in mine:
        theirs["blocked_view"] = mine["blocked_view"]
    frozen = {name for name, p in policy.named_parameters() if not p.requires_grad}
    if transition_only:  # --base's frozen weights and normalisers stay; the rest is DIR's
        trainable = {name for name, p in policy.named_parameters() if p.requires_grad}
        if not _same_shapes({k: theirs[k] for k in trainable if k in theirs},
                            {k: mine[k] for k in trainable}):  # fmt: skip
            raise CliError(
                f"--init-from: {directory}'s transition model is of another architecture."
            )
        policy.load_state_dict({**mine, **{k: theirs[k] for k in trainable}})
        return {**_source_meta(source, directory, policy), "transition_only": True}
    if not _same_shapes(theirs, mine):
        raise CliError(f"--init-from: {directory} is a Diff-Control of another architecture.")
    differ = [k for k in frozen if not torch.allclose(theirs[k], mine[k], rtol=1e-3, atol=1e-5)]
    if differ:
        raise CliError(
            f"--init-from: {directory} was trained on another base than --base (its "
            f"{differ[0]} differs; --init-transition-only takes its transition model alone)."
        )
    policy.load_state_dict(theirs)
    return _source_meta(source, directory, policy)


def _use_own_previous(args, dataset, device, rank: int) -> dict:
    """Sample every training window's own previous window with the --own-prev-from
    checkpoint and give `--own-prev-prob` of each batch those (what config.json records)."""
    import time

    from tqdm.auto import tqdm

    from policy.checkpoint import load_checkpoint
    from policy.diff_control import own_previous_windows

    source = load_checkpoint(args.own_prev_from, method="diff_control", task=args.task)
    shape = (source.config.window, source.config.execution_horizon)
    if shape != (dataset.window, dataset.execution_horizon):
        raise CliError(
            f"The checkpoint at {args.own_prev_from} plans W={shape[0]}, h={shape[1]}; this run's "
            f"windows are W={dataset.window}, h={dataset.execution_horizon}."
        )
    prob = 0.5 if args.own_prev_prob is None else args.own_prev_prob
    started = time.time()
    # Every process samples the same windows (the same seed), so DDP ranks agree.
    with tqdm(
        total=len(dataset),
        desc="own previous windows",
        unit="window",
        disable=rank != 0 or args.no_progress,
    ) as bar:
        windows = own_previous_windows(
            source.to(device),
            dataset,
            seed=args.seed,
            progress=lambda done: bar.update(done - bar.n),
        )
    dataset.use_own_previous(windows, prob)
    return {
        "from": str(args.own_prev_from),
        "prob": prob,
        "seconds": round(time.time() - started, 1),
    }


def _set_blocked_view(policy, dataset, data) -> dict:
    """Give a gated Diff-Control (transition_when="blocked") its blocked view: the mean of
    the dataset's recorded blocked frames. Returns what config.json records of it."""
    from policy.augment import blocked_frames

    if dataset.image is None or dataset.occluded is None or not bool(dataset.occluded.any()):
        raise CliError(
            f"--transition-when blocked needs recorded blocked frames (data/occluded), and "
            f"{data} has none: collect it with --occlusion-fraction above 0."
        )
    frames = blocked_frames(dataset.image.numpy(), dataset.occluded.numpy())
    policy.set_blocked_view(frames)
    return {"frames": len(frames), "from": str(data)}


def _cache_frozen_features(policy, dataset, rank: int, progress: bool = True) -> bool:
    """Stage two's base is frozen, so its image features of every frame can be computed once
    instead of at every step (docs/baselines.md). Not where batches swap
    frames (the blocked view: an augment, or blind transition training). Returns whether
    the features were cached."""
    vision = policy.obs_encoder.vision
    if (
        vision is None
        or dataset.image is None
        or dataset.augment is not None
        or policy.options.blind_transition_prob > 0
        or any(p.requires_grad for p in vision.parameters())
    ):
        return False
    from tqdm.auto import tqdm

    with tqdm(
        total=len(dataset.image),
        desc="image features",
        unit="frame",
        disable=rank != 0 or not progress,
    ) as bar:
        vision.eval()
        dataset.cache_image_features(vision, progress=lambda done: bar.update(done - bar.n))
    return True


def _train_config(args):
    from app.presets import train_preset
    from policy.train import TrainConfig

    preset = train_preset(args.task, args.method)
    for key in ("steps", "batch_size", "lr"):
        if getattr(args, key) is not None:
            preset[key] = getattr(args, key)
    return TrainConfig(
        **preset,
        seed=args.seed,
        half_weights=args.half,
        checkpoint_every=max(1, preset["steps"] // 5),
    )


def _say(rank: int, text: str) -> None:
    if rank == 0:
        print(text, flush=True)
