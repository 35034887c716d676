"""Can the drum's count be read from the sentence embedding of a held-out phrasing?

The drum policies read "hit the drum N times" only through its all-MiniLM-L6-v2 embedding
(policy/language.py). This probe asks whether the count is there to be read, apart from any
policy: it fits three readers on the embeddings of the training phrasings and scores them on
the held-out ones (scenes/drum_instructions.py), for the phrasings recorded with the
demonstrations (ten per count) and for those plus the extra phrasings a resampling run draws
from (twenty per count):

- nearest neighbour: the count of the most similar training phrasing (cosine);
- centroid: the count whose mean training embedding is most similar;
- linear: a multinomial logistic regression (`policy.language.fit_linear_reader`: one linear
  layer, full-batch L-BFGS in torch), the kind of map a policy's first layer can learn, and
  the reader `app.instructions.grounding` puts in front of every drum policy.

    python scripts/drum_language_probe.py
    python scripts/drum_language_probe.py --checkpoint assets/checkpoints/drum/diff_control

It prints one line per training set and reader, then each held-out phrasing a reader gets
wrong. It trains nothing else and needs no checkpoint; about ten seconds on a CPU. With
``--checkpoint`` it also probes the sentence as that policy's networks first see it: through
each language projection of its observation encoders (``ObservationEncoder.lang``, 384 to 32
values in the drum presets; Diff-Control's transition model reads the frozen base's, or with
``own_language`` its own ``transition.lang``, which is probed too), the
projected vectors scaled to unit length so that every reader compares directions, as it does
for the embeddings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from policy.language import fit_linear_reader  # noqa: E402


def readers(train_x: np.ndarray, train_y: np.ndarray):
    """The three readers fitted on (N, D) unit embeddings and their labels."""
    labels = np.unique(train_y)
    centroids = np.stack([train_x[train_y == c].mean(0) for c in labels])
    linear = fit_linear_reader(train_x, list(train_y))
    return {
        "nearest neighbour": lambda x: train_y[(x @ train_x.T).argmax(1)],
        "centroid": lambda x: labels[(x @ centroids.T).argmax(1)],
        "linear": lambda x: np.array(linear(x)),
    }


def language_projections(policy) -> dict:
    """name -> function from (M, L) embeddings to (M, F) unit vectors, one per observation
    encoder of `policy` that reads language, and the transition model's own projection where
    it has one (`DiffControlOptions.own_language`)."""
    import torch

    from policy.obs_encoder import ObservationEncoder

    found = {}
    layers = []
    for name, module in policy.named_modules():
        if isinstance(module, ObservationEncoder) and module.lang is not None:
            layers.append((f"{name}.lang" if name else "lang", module.lang))
    own = getattr(getattr(policy, "transition", None), "lang", None)
    if own is not None:  # Diff-Control's own_language: the transition model's projection
        layers.append(("transition.lang", own))
    for name, module in layers:

        def project(x: np.ndarray, layer=module) -> np.ndarray:
            with torch.no_grad():
                y = layer(torch.as_tensor(x, dtype=layer.weight.dtype)).double().numpy()
            return y / np.linalg.norm(y, axis=1, keepdims=True)

        found[name] = project
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--checkpoint", type=Path, default=None,
        help="also probe the embeddings through this policy's language projections "
        "(a drum checkpoint directory, e.g. assets/checkpoints/drum/diff_control)",
    )  # fmt: skip
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    views = {"embedding": lambda x: x}
    if args.checkpoint is not None:
        from policy.checkpoint import load_checkpoint
        from policy.errors import PolicyError

        try:
            policy = load_checkpoint(args.checkpoint)
        except (PolicyError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        projections = language_projections(policy)
        if not projections:
            print(f"error: {args.checkpoint} is a policy that reads no language "
                  f"(task {policy.config.task!r}).", file=sys.stderr)  # fmt: skip
            return 2
        views.update(projections)
    from policy.language import get_text_encoder
    from scenes.drum_instructions import (
        EXTRA_TRAINING_INSTRUCTIONS,
        HELD_OUT_INSTRUCTIONS,
        TRAINING_INSTRUCTIONS,
    )

    encoder = get_text_encoder()

    def embedded(table: dict[int, tuple[str, ...]]):
        texts = [t for n in sorted(table) for t in table[n]]
        counts = np.array([n for n in sorted(table) for _ in table[n]])
        return encoder.encode(texts), counts, texts

    test_x, test_y, test_texts = embedded(HELD_OUT_INSTRUCTIONS)
    sets = {
        "recorded (10 per count)": TRAINING_INSTRUCTIONS,
        "recorded + extra (20 per count)": {
            n: TRAINING_INSTRUCTIONS[n] + EXTRA_TRAINING_INSTRUCTIONS[n]
            for n in TRAINING_INSTRUCTIONS
        },
    }
    print(f"{len(test_texts)} held-out phrasings, counts 1-5")
    train_sets = {name: embedded(table)[:2] for name, table in sets.items()}  # encoded once
    for view, transform in views.items():
        if len(views) > 1:
            print(f"-- {view}" + (" (the sentence embedding itself)" if view == "embedding"
                                  else f" of {args.checkpoint}"))  # fmt: skip
        for name, (train_x, train_y) in train_sets.items():
            predictors = readers(transform(train_x), train_y)
            for reader, predict in predictors.items():
                guess = predict(transform(test_x))
                pairs = zip(test_texts, guess, test_y, strict=True)
                wrong = [f"{t!r} -> {g}" for t, g, y in pairs if g != y]
                print(f"{name:32s} {reader:18s} {np.mean(guess == test_y):6.0%}"
                      + (f"   wrong: {'; '.join(wrong)}" if wrong else ""))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
