"""Where does Diff-Control lose a held-out phrasing: in its base or in its transition model?

    python scripts/drum_language_split.py --held-out-in base -- --task drum \
        --method diff_control --count 3 --held-out --trials 25 --seed 500 --json

runs `diffcontrol eval` with everything after `--` (held-out phrasings, the eager path),
except that Diff-Control's two language readers get different sentences of the same count.
Both the frozen base U-Net and the transition model read the instruction through the FiLM
vector of the observation features (policy/diffusion_policy.py, `predict_noise`); here each
gets its own:

- `--held-out-in base`: the base reads the trial's held-out phrasing, the transition model
  the training phrasing nearest to it (cosine of the all-MiniLM-L6-v2 embeddings, among the
  phrasings recorded with the demonstrations, scenes/drum_instructions.py);
- `--held-out-in transition`: the other way round;
- `--held-out-in neither`: both read that nearest training phrasing.

Beside plain `--held-out` (both read the held-out phrasing) and the training phrasings, the
three say which reader the held-out gap is in. A diagnostic, not an evaluation protocol; the
fast path is refused, because it fuses the one FiLM vector both readers share.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

PLACES = ("base", "transition", "neither")


def nearest_training(encoder) -> tuple:
    """(held-out embeddings (M, L), the nearest recorded training phrasing's embedding of the
    same count for each (M, L), [(held-out text, nearest text)]), as float32 tensors."""
    import numpy as np
    import torch

    from scenes.drum_instructions import HELD_OUT_INSTRUCTIONS, TRAINING_INSTRUCTIONS

    held, near, pairs = [], [], []
    for n, texts in sorted(HELD_OUT_INSTRUCTIONS.items()):
        options = list(TRAINING_INSTRUCTIONS[n])
        known = encoder.encode(options)
        for text, x in zip(texts, encoder.encode(list(texts)), strict=True):
            i = int(np.argmax(known @ x))
            held.append(x)
            near.append(known[i])
            pairs.append((text, options[i]))
    as_tensor = lambda rows: torch.as_tensor(np.stack(rows), dtype=torch.float32)  # noqa: E731
    return as_tensor(held), as_tensor(near), pairs


def split_language(held_out_in: str, held, near) -> None:
    """Make every `DiffControlPolicy` feed its base and its transition model the sentences
    `held_out_in` says: the held-out one (whatever the episode gave, which must be one of
    `held`) or its nearest training phrasing (`near`, row for row)."""
    import torch

    from policy.diff_control import DiffControlPolicy
    from policy.errors import ConfigError

    if held_out_in not in PLACES:
        raise ConfigError(f"--held-out-in should be one of {', '.join(PLACES)}.")
    encode = DiffControlPolicy.encode_obs

    def nearest(lang: torch.Tensor) -> torch.Tensor:
        similarity = torch.nn.functional.normalize(lang, dim=-1) @ held.T
        best, index = similarity.max(-1)
        if bool((best < 0.999).any()):
            raise ConfigError(
                "The instruction is not a held-out phrasing: pass --held-out to the eval."
            )
        return near[index]

    def encode_obs(self, obs):
        held_feature = encode(self, obs)
        near_feature = encode(self, {**obs, "lang": nearest(obs["lang"])})
        base, transition = {
            "base": (held_feature, near_feature),
            "transition": (near_feature, held_feature),
            "neither": (near_feature, near_feature),
        }[held_out_in]
        return torch.cat([base, transition], dim=-1)

    def predict_noise(self, sample, timestep, obs_feature, prev_norm=None):
        base, transition = obs_feature.chunk(2, dim=-1)
        control = self.control(sample, self.unet.condition(timestep, transition), prev_norm)
        cond = self.unet.condition(timestep, base)
        return self.unet(sample, timestep, base, control, cond=cond)

    DiffControlPolicy.encode_obs = encode_obs
    DiffControlPolicy.predict_noise = predict_noise


def main(argv: list[str] | None = None) -> int:
    from app.cli import wrapper_arguments

    ours, theirs = wrapper_arguments(argv)
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--held-out-in",
        choices=PLACES,
        required=True,
        help="which reader gets the held-out phrasing; the other its nearest training phrasing",
    )
    p.add_argument(
        "--pairs", action="store_true", help="print each held-out phrasing's nearest and stop"
    )
    args = p.parse_args(ours)
    from policy.language import get_text_encoder

    held, near, pairs = nearest_training(get_text_encoder())
    if args.pairs:
        for text, known in pairs:
            print(f"{text!r:48} -> {known!r}")
        return 0
    if not theirs:
        p.error("give the `diffcontrol eval` arguments after `--`")
    if "--fast" in theirs:
        p.error("the fast path shares one FiLM vector between the readers: leave out --fast")
    if "--held-out" not in theirs:
        p.error("the split is for held-out phrasings: pass --held-out to the eval")
    if "diff_control" not in theirs:
        p.error("only Diff-Control has two readers: pass --method diff_control to the eval")
    split_language(args.held_out_in, held, near)
    from app.cli import main as cli

    return cli(["eval", *theirs])


if __name__ == "__main__":
    sys.exit(main())
