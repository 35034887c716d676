"""What trained each shipped checkpoint: one row per (task, method), nothing merged.

    PRESETS[("drum", "diff_control")]   # read it as it is; no override dicts

The command line can override the step count, batch size and learning rate (`diffcontrol
train --steps/--batch-size/--lr`; `--steps` sets both of Diff-Control's stages). Diff-Control's
two stages (the base as `diffusion_policy`, then the transition model) both use its row's
optimiser settings, the transition model its row's `transition_steps` and `transition_lr`
where they are given (`--steps` and `--lr` set both stages). Why the numbers are what they
are (what was tried on this machine) is in docs/architecture.md, "Training presets".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from policy.bcz_lstm import BCZLSTMOptions
from policy.diff_control import DiffControlOptions
from policy.diffusion_policy import DiffusionOptions
from policy.image_bc import ImageBCOptions
from policy.modattn import ModAttnOptions
from policy.unet import UNetOptions

#: Channels of the first ResNet-18 stage of the robot tasks' image encoder (64 in ResNet-18).
VISION_WIDTH = 16


@dataclass(frozen=True)
class Preset:
    """The training of one (task, method).

    Attributes:
        steps, batch_size, lr, warmup_steps: `policy.train.TrainConfig`'s, per stage.
        options: the method's options dataclass (`PolicyConfig.method_options`); for
            Diff-Control it includes its stage two's own options (blind_transition_prob).
        vision_width: `PolicyConfig.vision_width` (robot tasks).
        occlusion_swap: the chance a training window's frame is swapped for a recorded
            blocked frame (`policy.augment.OcclusionAugment`); 0 for none.
        transition_steps: Diff-Control only: the steps of its stage two (the transition
            model), if not `steps`.
        transition_lr: Diff-Control only: the learning rate of its stage two, if not `lr`.
        resample_phrasings: each training window's instruction is drawn afresh from the
            training phrasings that mean the same (`app.datasets`; the drum's
            `scenes.drum_instructions.paraphrases`) instead of its episode's recorded one.
    """

    steps: int
    batch_size: int
    lr: float
    warmup_steps: int
    options: Any
    vision_width: int = VISION_WIDTH
    occlusion_swap: float = 0.0
    transition_steps: int | None = None
    transition_lr: float | None = None
    resample_phrasings: bool = False

    def train_settings(self) -> dict[str, Any]:
        """steps, batch_size, lr, warmup_steps as `TrainConfig` keywords."""
        return {
            "steps": self.steps,
            "batch_size": self.batch_size,
            "lr": self.lr,
            "warmup_steps": self.warmup_steps,
        }


_UNET = UNetOptions(down_dims=(32, 64, 128), kernel_size=5, n_groups=8, step_embed_dim=32)
_DIFFUSION = DiffusionOptions(unet=_UNET, num_train_timesteps=100, sampler="ddim", inference_steps=10)  # fmt: skip
_DIFF_CONTROL = DiffControlOptions(**{f.name: getattr(_DIFFUSION, f.name) for f in dataclasses.fields(_DIFFUSION)})  # fmt: skip
_DIFF_CONTROL_BLIND = dataclasses.replace(_DIFF_CONTROL, blind_transition_prob=0.5)

# fmt: off
PRESETS: dict[tuple[str, str], Preset] = {
    ("cosine", "diffusion_policy"): Preset(2000, 128, 1e-3, 100, _DIFFUSION, vision_width=32),
    ("cosine", "diff_control"):     Preset(2000, 128, 1e-3, 100, _DIFF_CONTROL, vision_width=32),
    ("duck", "diffusion_policy"):   Preset(16000, 32, 1e-3, 200, _DIFFUSION, occlusion_swap=0.1),
    ("duck", "diff_control"):       Preset(16000, 32, 1e-3, 200, _DIFF_CONTROL_BLIND, occlusion_swap=0.1),
    ("duck", "image_bc"):           Preset(2000, 32, 3e-4, 200, ImageBCOptions(), occlusion_swap=0.1),
    ("duck", "modattn"):            Preset(2000, 32, 3e-4, 200, ModAttnOptions(), occlusion_swap=0.1),
    ("duck", "bcz_lstm"):           Preset(2000, 32, 3e-4, 200, BCZLSTMOptions(), occlusion_swap=0.1),
    ("drum", "diffusion_policy"):   Preset(10000, 32, 1e-3, 200, _DIFFUSION),
    ("drum", "diff_control"):       Preset(10000, 32, 1e-3, 200, _DIFF_CONTROL, transition_steps=30000, transition_lr=2e-3),
    ("drum", "image_bc"):           Preset(2000, 32, 3e-4, 200, ImageBCOptions()),
    ("drum", "modattn"):            Preset(2000, 32, 3e-4, 200, ModAttnOptions()),
    ("drum", "bcz_lstm"):           Preset(2000, 32, 3e-4, 200, BCZLSTMOptions()),
}
# fmt: on


def preset(task: str, method: str) -> Preset:
    if (task, method) not in PRESETS:
        have = ", ".join(m for t, m in PRESETS if t == task)
        raise ValueError(f"No training preset for {method} on {task}; there are: {have}.")
    return PRESETS[(task, method)]


def train_preset(task: str, method: str) -> dict[str, Any]:
    """The optimiser settings of (task, method) as `TrainConfig` keywords."""
    return preset(task, method).train_settings()


def method_options(task: str, method: str) -> Any:
    """The options dataclass (task, method) is built with."""
    return preset(task, method).options


def transition_options(task: str) -> dict[str, Any]:
    """Diff-Control's own options for its stage two (`DiffControlPolicy.from_base`)."""
    options = preset(task, "diff_control").options
    return {
        "blind_transition_prob": options.blind_transition_prob,
        "prev_noise": options.prev_noise,
        "align_previous": options.align_previous,
        "lang_noise": options.lang_noise,
        "own_language": options.own_language,
        "paraphrase_weight": options.paraphrase_weight,
    }
