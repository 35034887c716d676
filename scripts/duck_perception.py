"""How precisely a duck policy's image features tell where the duck is.

    python scripts/duck_perception.py probe CHECKPOINT [--fit-data D] --data HELD_OUT
    python scripts/duck_perception.py dedicated --fit-data D --data HELD_OUT [--steps N]

`probe` reads the frames a policy replans from (every h-th control step, camera clear) through
the checkpoint's image encoder, fits a ridge regression from those features and the arm's
pose to the duck's x, y on `--fit-data`, and reports its error on `--data` (collect scenes
the checkpoint never saw, e.g. `diffcontrol collect --task duck --episodes 40 --seed 7000
--occlusion-fraction 0 --out HELD_OUT`). A linear read-out is what the U-Net's FiLM layers
take from the features. A checkpoint trained with a target head (`diffcontrol train
--target-weight`) also reports its head's reading. `dedicated` trains the same encoder
(ResNet18GN, the presets' width) to read only the duck's x, y, from scratch: how precisely
one frame at this resolution can tell where the duck is. Errors are in cm, over the
held-out frames: median, mean, 90th percentile.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


class PerceptionError(Exception):
    """A bad input, reported in one line."""


def replan_frames(path: str, every: int | None = None, limit: int | None = None, seed: int = 0):
    """(images (N, H, W, 3) uint8, ee_pose (N, 7), duck_xy (N, 2)) of the clear frames at
    control steps 0, every, 2 x every, ... of each episode of the zarr dataset at `path`
    (default: the duck's execution horizon h, where a policy replans)."""
    import zarr

    from scenes import task_config

    every = task_config("duck").execution_horizon if every is None else every

    if not Path(path).exists():
        raise PerceptionError(f"No dataset at {path} (make one with `diffcontrol collect`).")
    try:
        z = zarr.open_group(path, mode="r")
        ends = np.asarray(z["meta/episode_ends"][:])
        data = {k: z[f"data/{k}"] for k in ("image", "ee_pose", "target_pos")}
        occluded = np.asarray(z["data/occluded"][:]) if "occluded" in z["data"] else None
    except (KeyError, ValueError, OSError) as exc:
        raise PerceptionError(f"{path} is not a duck dataset with images and the duck's "
                              f"position ({exc}).") from None  # fmt: skip
    starts = np.r_[0, ends[:-1]]
    episode = np.repeat(np.arange(len(ends)), ends - starts)
    step = np.arange(int(ends[-1]) if len(ends) else 0) - starts[episode]
    keep = step % every == 0
    if occluded is not None:
        keep &= occluded == 0
    index = np.flatnonzero(keep)
    if limit is not None and len(index) > limit:
        index = np.sort(np.random.default_rng(seed).choice(index, limit, replace=False))
    if len(index) == 0:
        raise PerceptionError(f"{path} has no clear replan frames.")
    images = data["image"].get_orthogonal_selection((index,))
    ee = np.asarray(data["ee_pose"][:])[index]
    duck = np.asarray(data["target_pos"][:])[index, :2]
    return np.asarray(images), ee.astype(np.float32), duck.astype(np.float64)


def _tensor(images: np.ndarray):
    import torch

    return torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255


def error_cm(predicted: np.ndarray, truth: np.ndarray) -> dict:
    err = np.linalg.norm(predicted - truth, axis=1) * 100
    return {"median_cm": round(float(np.median(err)), 2), "mean_cm": round(float(err.mean()), 2),
            "p90_cm": round(float(np.percentile(err, 90)), 2), "frames": int(len(err))}  # fmt: skip


def ridge(x: np.ndarray, y: np.ndarray, strength: float = 1e-3) -> np.ndarray:
    """Weights w of min |[x, 1] w - y|^2 + strength |w|^2."""
    x = np.c_[x, np.ones(len(x))]
    return np.linalg.solve(x.T @ x + strength * np.eye(x.shape[1]), x.T @ y)


def _ridge_apply(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.c_[x, np.ones(len(x))] @ w


def probe(checkpoint: str, fit_data: str, data: str, fit_frames: int = 3000) -> dict:
    import torch

    from policy.checkpoint import load_checkpoint, read_checkpoint_config
    from policy.errors import PolicyError

    try:
        method = read_checkpoint_config(checkpoint)["method"]
        policy = load_checkpoint(checkpoint, method=method, task="duck").eval()
    except (PolicyError, KeyError) as exc:
        raise PerceptionError(str(exc)) from None
    encoder = getattr(getattr(policy, "obs_encoder", None), "vision", None)
    if encoder is None:
        raise PerceptionError(
            f"{checkpoint} holds {method}; the probe reads the diffusion methods' image "
            "encoder (diffusion_policy, diff_control)."
        )

    def features(images):
        with torch.no_grad():
            return np.concatenate(
                [encoder(_tensor(images[k : k + 100])).numpy() for k in range(0, len(images), 100)]
            )

    fit_img, fit_ee, fit_duck = replan_frames(fit_data, limit=fit_frames)
    img, ee, duck = replan_frames(data)
    w = ridge(np.c_[features(fit_img), fit_ee], fit_duck)
    out = {"checkpoint": checkpoint, "method": method, "fit_data": fit_data, "data": data,
           "ridge": error_cm(_ridge_apply(np.c_[features(img), ee], w), duck)}  # fmt: skip
    if getattr(policy, "target_head", None) is not None:
        lang_dim = policy.config.lang_dim or 0
        obs = {"image": _tensor(img), "state": torch.from_numpy(ee),
               "lang": torch.zeros(len(img), lang_dim)}  # fmt: skip
        if not lang_dim:
            del obs["lang"]
        out["target_head"] = error_cm(policy.predict_target(obs).numpy()[:, :2], duck)
    return out


def dedicated(fit_data: str, data: str, steps: int = 3000, seed: int = 0, progress=True) -> dict:
    import torch
    from tqdm.auto import trange

    from app.presets import VISION_WIDTH
    from policy.vision import ResNet18GN

    torch.manual_seed(seed)
    fit_img, _, fit_duck = replan_frames(fit_data, every=1)
    img, _, duck = replan_frames(data)
    mean, std = fit_duck.mean(0), fit_duck.std(0) + 1e-9
    net = torch.nn.Sequential(
        ResNet18GN(width=VISION_WIDTH, out_dim=64), torch.nn.Mish(), torch.nn.Linear(64, 2)
    )
    optimiser = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-6)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, 1e-3, total_steps=steps)
    rng = np.random.default_rng(seed)
    target = torch.from_numpy((fit_duck - mean) / std).float()
    for _ in trange(steps, desc="encoder", disable=not progress):
        rows = rng.choice(len(fit_img), 32)
        loss = ((net(_tensor(fit_img[rows])) - target[rows]) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    net.eval()
    with torch.no_grad():
        read = np.concatenate(
            [net(_tensor(img[k : k + 200])).numpy() for k in range(0, len(img), 200)]
        )
    return {"fit_data": fit_data, "data": data, "steps": steps,
            "dedicated_encoder": error_cm(read * std + mean, duck)}  # fmt: skip


def _line(name: str, e: dict) -> str:
    return (f"{name}: duck x, y read {e['median_cm']} cm off (median), {e['mean_cm']} cm "
            f"(mean), {e['p90_cm']} cm (90 %), {e['frames']} held-out frames")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("probe", help="a checkpoint's image features, read linearly")
    p.add_argument("checkpoint")
    d = sub.add_parser("dedicated", help="the same encoder trained to read the duck only")
    d.add_argument("--steps", type=int, default=3000, help="optimiser steps (batch 32)")
    d.add_argument("--no-progress", action="store_true")
    for s in (p, d):
        s.add_argument("--fit-data", default="data/duck_v4.zarr",
                       help="dataset the read-out (or the encoder) is fitted on")  # fmt: skip
        s.add_argument("--data", required=True, help="held-out dataset: scenes to test on")
        s.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    try:
        if args.command == "probe":
            out = probe(args.checkpoint, args.fit_data, args.data)
        else:
            if args.steps < 1:
                raise PerceptionError(f"--steps should be at least 1. Got {args.steps}.")
            out = dedicated(args.fit_data, args.data, args.steps, progress=not args.no_progress)
    except PerceptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
    else:
        for key in ("ridge", "target_head", "dedicated_encoder"):
            if key in out:
                print(_line(key.replace("_", " "), out[key]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
