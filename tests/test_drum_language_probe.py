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


def test_the_projections_are_the_policys_own_language_layers():
    import torch

    from policy.diff_control import DiffControlPolicy
    from tests.policy_helpers import tiny_policy, trained_like_base

    m = load_script("drum_language_probe")
    base = trained_like_base(lang_dim=384)
    dc = DiffControlPolicy.from_base(base)
    projections = m.language_projections(dc)
    # the transition model reads the frozen base's encoder: one projection, not two
    assert len(projections) == 1
    (project,) = projections.values()
    x = np.random.default_rng(0).normal(size=(3, 384))
    with torch.no_grad():
        want = dc.obs_encoder.lang(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(project(x), want, rtol=1e-5, atol=1e-6)
    assert m.language_projections(tiny_policy()) == {}  # a policy that reads no language


def test_a_checkpoint_it_cannot_use_gets_one_line(tmp_path, capsys, monkeypatch):
    from policy.checkpoint import save_checkpoint
    from tests.policy_helpers import tiny_policy

    m = load_script("drum_language_probe")
    save_checkpoint(tmp_path / "no_lang", tiny_policy(), training_steps=1)
    cases = ((tmp_path / "missing", "No checkpoint"), (tmp_path / "no_lang", "reads no language"))
    for directory, words in cases:
        monkeypatch.setattr("sys.argv", ["probe", "--checkpoint", str(directory)])
        assert m.main() == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and len(err.strip().splitlines()) == 1, err
        assert words in err, err


def test_a_transition_model_with_its_own_projection_is_probed_through_it():
    import torch

    from policy.diff_control import DiffControlPolicy
    from tests.policy_helpers import trained_like_base

    m = load_script("drum_language_probe")
    dc = DiffControlPolicy.from_base(trained_like_base(lang_dim=384), own_language=True)
    with torch.no_grad():
        dc.transition.lang.weight.add_(torch.randn_like(dc.transition.lang.weight))
    projections = m.language_projections(dc)
    assert set(projections) == {"obs_encoder.lang", "transition.lang"}
    x = np.random.default_rng(1).normal(size=(3, 384))
    with torch.no_grad():
        want = dc.transition.lang(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(projections["transition.lang"](x), want, rtol=1e-5, atol=1e-6)
