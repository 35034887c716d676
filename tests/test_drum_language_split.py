"""scripts/drum_language_split.py: the base and the transition model read different sentences."""

import pytest
import torch

from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from scenes.drum_instructions import (
    HELD_OUT_INSTRUCTIONS,
    TRAINING_INSTRUCTIONS,
    parse_hit_count,
)
from tests.policy_helpers import load_script, random_batch, trained_like_base

L = 8


@pytest.fixture
def restore_policy_class(monkeypatch):
    """split_language patches the class; put the methods back after each test."""
    for name in ("encode_obs", "predict_noise"):
        monkeypatch.setattr(DiffControlPolicy, name, getattr(DiffControlPolicy, name))


def _policy_and_sentences():
    policy = DiffControlPolicy.from_base(trained_like_base(lang_dim=L))
    with torch.no_grad():  # a transition model that does something
        for p in policy.transition.parameters():
            p.add_(0.05 * torch.randn_like(p))
    g = torch.Generator().manual_seed(3)
    held = torch.nn.functional.normalize(torch.randn(2, L, generator=g), dim=-1)
    near = torch.nn.functional.normalize(torch.randn(2, L, generator=g), dim=-1)
    return policy.eval(), held, near


def _eps(policy, obs, lang_base, lang_transition, x, t, prev):
    """What the unpatched model predicts with each reader given its own sentence."""
    unet = policy.unet
    f_base = policy.encode_obs({**obs, "lang": lang_base})
    f_transition = policy.encode_obs({**obs, "lang": lang_transition})
    control = policy.transition(x, prev, unet.condition(t, f_transition))
    return unet(x, t, f_base, control, cond=unet.condition(t, f_base))


@pytest.mark.parametrize("place", ["base", "transition", "neither"])
def test_each_reader_gets_the_sentence_the_place_names(place, restore_policy_class):
    split = load_script("drum_language_split")
    policy, held, near = _policy_and_sentences()
    batch = random_batch(policy.config, batch=2)
    obs = {"state": batch["state"], "lang": held}
    prev = policy.action_normalizer.normalize(batch["prev_action"])
    x, t = torch.randn(2, policy.config.window, policy.config.action_dim), torch.tensor([5, 9])
    with torch.no_grad():
        want = _eps(
            policy,
            obs,
            held if place == "base" else near,
            held if place == "transition" else near,
            x,
            t,
            prev,
        )
        both_held = _eps(policy, obs, held, held, x, t, prev)
        split.split_language(place, held, near)
        got = policy.predict_noise(x, t, policy.encode_obs(obs), prev)
    torch.testing.assert_close(got, want)
    assert not torch.allclose(got, both_held)  # the substitution reaches the output


def test_an_instruction_that_is_not_held_out_is_refused(restore_policy_class):
    split = load_script("drum_language_split")
    policy, held, near = _policy_and_sentences()
    split.split_language("base", held, near)
    obs = {"state": random_batch(policy.config, batch=1)["state"], "lang": near[:1]}
    with pytest.raises(ConfigError, match="not a held-out phrasing"):
        policy.encode_obs(obs)


def test_every_held_out_phrasing_pairs_with_a_training_phrasing_of_its_count():
    split = load_script("drum_language_split")
    from policy.language import get_text_encoder

    held, near, pairs = split.nearest_training(get_text_encoder())
    assert len(pairs) == sum(len(v) for v in HELD_OUT_INSTRUCTIONS.values()) == len(held)
    for text, known in pairs:
        n = parse_hit_count(text)
        assert known in TRAINING_INSTRUCTIONS[n] and parse_hit_count(known) == n
    assert torch.allclose(held.norm(dim=-1), torch.ones(len(held)), atol=1e-4)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--fast", "--held-out"], "leave out --fast"),
        ([], "pass --held-out"),
    ],
)
def test_the_split_refuses_evals_it_cannot_split(extra, message, capsys):
    split = load_script("drum_language_split")
    argv = ["--held-out-in", "base", "--", "--task", "drum", "--method", "diff_control", *extra]
    with pytest.raises(SystemExit) as exc:
        split.main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
