"""scripts/drum_language_probe.py: the readers that ask whether an embedding holds the count."""

from __future__ import annotations

import numpy as np

from tests.policy_helpers import load_script


def _clusters(rng, labels, per_label=12, dim=16, spread=0.15):
    centres = rng.normal(size=(len(labels), dim))
    x = np.concatenate([c + spread * rng.normal(size=(per_label, dim)) for c in centres])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x, np.repeat(np.asarray(labels), per_label), centres


def test_the_readers_recover_separable_labels_and_not_shuffled_ones():
    m = load_script("drum_language_probe")
    rng = np.random.default_rng(0)
    labels = [1, 2, 3, 4, 5]
    train_x, train_y, centres = _clusters(rng, labels)
    test_x = np.concatenate([c + 0.15 * rng.normal(size=(6, 16)) for c in centres])
    test_x /= np.linalg.norm(test_x, axis=1, keepdims=True)
    test_y = np.repeat(np.asarray(labels), 6)
    for name, predict in m.readers(train_x, train_y).items():
        guess = predict(test_x)
        assert set(guess) <= set(labels), name  # the labels themselves, not class indices
        assert np.mean(guess == test_y) >= 0.9, name
    # trained on shuffled labels, no reader can know the held-out ones: near chance (20 %)
    shuffled = rng.permutation(train_y)
    for name, predict in m.readers(train_x, shuffled).items():
        assert np.mean(predict(test_x) == test_y) <= 0.5, name
