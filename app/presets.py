"""Default policy and training settings per task and method, in one place.

The shipped checkpoints were trained with exactly these (see README); the command line can
override the step count, batch size and learning rate.
"""

from __future__ import annotations

from typing import Any

# U-Net widths: small for the 1-D toy, larger for the arm's 7-D windows.
UNET = {
    "cosine": {"down_dims": [32, 64, 128], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 32},
    "duck": {"down_dims": [32, 64, 128], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 32},
    "drum": {"down_dims": [32, 64, 128], "kernel_size": 5, "n_groups": 8, "step_embed_dim": 32},
}

TRAIN: dict[str, dict[str, Any]] = {
    # steps, batch size and learning rate per task; Diff-Control's stage two uses the same.
    "cosine": {"steps": 2000, "batch_size": 128, "lr": 1e-3, "warmup_steps": 100},
    "duck": {"steps": 3000, "batch_size": 32, "lr": 3e-4, "warmup_steps": 200},
    "drum": {"steps": 3000, "batch_size": 32, "lr": 3e-4, "warmup_steps": 200},
}

# Channels of the first ResNet-18 stage (64 in the real ResNet-18). 16 keeps a training step
# at about 0.2 s for a batch of 32 96x96 frames on one CPU core, so that each run fits in the
# 45 minutes a CPU-only reproduction is allowed.
VISION_WIDTH = 16

DIFFUSION_METHODS = ("diffusion_policy", "diff_control")

# Steps of each diffusion stage where they differ from TRAIN's. On the drum, 3000 -> 6000 steps
# halved the execution gap (2.7 -> 1.3 cm for Diffusion Policy); 10000 per stage is about 20
# minutes for the base and 15 for the transition model on two CPU threads, inside the 45-minute
# budget of each run. The duck's 3000 steps (31 epochs of its 50 demonstrations) left Diffusion
# Policy at 12 % and Diff-Control at 36 %; 8000 is about 15 + 11 minutes.
DIFFUSION_STEPS = {"drum": 10000, "duck": 8000}

# The regression baselines converge in fewer steps than a diffusion model (they fit one mean
# window rather than a denoising field over all noise levels).
BASELINE_STEPS = {"duck": 2000, "drum": 2000}


# Learning rate of the diffusion methods where it differs from TRAIN's: on the drum, 3e-4 left
# the loss at 0.035 after 3000 steps with jagged windows (z jumping 5-10 cm between steps);
# 1e-3 reached 0.022 (base) and 0.018 (transition model) in the same steps. On the duck, 0.032
# against 0.014 (base), and the execution gap fell from 7 cm to about 3 cm.
DIFFUSION_LR = {"drum": 1e-3, "duck": 1e-3}


# Training for a blocked camera (issue 10), the same for every method of a task: the chance
# that a training window's frame is swapped for one of the dataset's recorded blocked frames
# (`policy.augment.OcclusionAugment`), on top of the occluder intervals recorded in the
# demonstrations. docs/evaluation.md ("Occlusion") argues the figure. Tasks not listed, or
# datasets without recorded blocked frames, train without it.
OCCLUSION_SWAP = {"duck": 0.1}

# Diff-Control's blind training (`DiffControlOptions.blind_transition_prob`): the share of the
# transition model's training windows that are given the blocked view besides those already
# blocked. docs/baselines.md says why; `--blind-transition-prob 0` is the ablation.
BLIND_TRANSITION = {"duck": 0.5}


def transition_options(task: str) -> dict[str, Any]:
    """Diff-Control's own options for its stage two (`DiffControlPolicy.from_base`)."""
    return {"blind_transition_prob": BLIND_TRANSITION.get(task, 0.0)}


def train_preset(task: str, method: str) -> dict[str, Any]:
    preset = dict(TRAIN[task])
    if method not in DIFFUSION_METHODS and task in BASELINE_STEPS:
        preset["steps"] = BASELINE_STEPS[task]
    if method in DIFFUSION_METHODS and task in DIFFUSION_LR:
        preset["lr"] = DIFFUSION_LR[task]
    if method in DIFFUSION_METHODS and task in DIFFUSION_STEPS:
        preset["steps"] = DIFFUSION_STEPS[task]
    return preset


def method_options(task: str, method: str) -> dict[str, Any]:
    if method in DIFFUSION_METHODS:
        return {
            "unet": dict(UNET[task]),
            "num_train_timesteps": 100,
            "sampler": "ddim",
            "inference_steps": 10,
        }
    return {}
