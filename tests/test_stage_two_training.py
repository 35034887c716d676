"""What Diff-Control's stage two can train with besides the paper's recipe: image features of
the frozen base computed once, instructions resampled from their count's training phrasings,
and noise on the previous window (issue 14)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy.augment import OcclusionAugment
from policy.dataset import WindowDataset
from policy.diff_control import DiffControlOptions, DiffControlPolicy, own_previous_windows
from policy.errors import ConfigError, DatasetError
from tests.policy_helpers import random_batch, trained_like_base

SIDE = 32


def image_dataset(n_per_episode=(12, 9), lang_dim=4, augment=None):
    rng = np.random.default_rng(0)
    n = sum(n_per_episode)
    return WindowDataset(
        rng.normal(size=(n, 2)).astype(np.float32),
        np.cumsum(n_per_episode),
        window=8,
        execution_horizon=4,
        state=rng.normal(size=(n, 3)).astype(np.float32),
        image=rng.integers(0, 256, size=(n, SIDE, SIDE, 3), dtype=np.uint8),
        episode_lang=np.eye(len(n_per_episode), lang_dim, dtype=np.float32),
        augment=augment,
    )


@pytest.fixture
def base():
    return trained_like_base(action_dim=2, state_dim=3, image_size=SIDE, vision_width=8)


# ---- image features computed once ----------------------------------------------------------


def test_cached_features_are_the_frozen_encoders_and_give_the_same_loss(base):
    dc = DiffControlPolicy.from_base(base)
    ds = image_dataset()
    rows = torch.arange(len(ds))
    with_images = ds.batch(rows)
    ds.cache_image_features(dc.obs_encoder.vision, batch_size=5)
    cached = ds.batch(rows)
    assert "image" not in cached and cached["image_feature"].shape == (len(ds), 64)
    with torch.no_grad():
        assert torch.allclose(
            cached["image_feature"], dc.obs_encoder.vision(with_images["image"]), atol=1e-5
        )
    torch.manual_seed(3)
    loss_images = dc.compute_loss(with_images)
    torch.manual_seed(3)
    loss_cached = dc.compute_loss(cached)
    assert torch.allclose(loss_images, loss_cached, atol=1e-6)


def test_features_are_not_cached_where_batches_swap_frames():
    frames = torch.rand(2, 3, SIDE, SIDE)
    ds = image_dataset(augment=OcclusionAugment(frames, 0.5))
    with pytest.raises(DatasetError, match="augmented"):
        ds.cache_image_features(lambda x: x.mean((2, 3)))


def test_a_feature_batch_of_the_wrong_width_is_refused(base):
    batch = random_batch(base.config, batch=3)
    batch["image_feature"] = torch.zeros(3, 5)
    with pytest.raises(ConfigError, match="image_feature"):
        base.compute_loss(batch)


def test_stage_two_caches_only_a_frozen_encoder_whose_frames_stay_as_they_are(base):
    from app.train import _cache_frozen_features

    dc = DiffControlPolicy.from_base(base)
    assert _cache_frozen_features(dc, image_dataset(), rank=1)
    frames = torch.rand(2, 3, SIDE, SIDE)
    assert not _cache_frozen_features(
        dc, image_dataset(augment=OcclusionAugment(frames, 0.5)), rank=1
    )
    blind = DiffControlPolicy.from_base(base, blind_transition_prob=0.5)
    ds = image_dataset()
    assert not _cache_frozen_features(blind, ds, rank=1) and ds.image_feature is None
    for p in dc.obs_encoder.vision.parameters():  # an encoder that trains
        p.requires_grad_(True)
    assert not _cache_frozen_features(dc, image_dataset(), rank=1)


# ---- instructions resampled from their meaning's phrasings ----------------------------------


def test_each_window_draws_its_instruction_from_its_own_episodes_choices():
    ds = image_dataset(lang_dim=3)
    bank = np.arange(12, dtype=np.float32).reshape(4, 3)
    ds.resample_lang(bank, [[0, 2], [1, 3, 3]])
    torch.manual_seed(0)
    seen = {0: set(), 1: set()}
    for _ in range(30):
        rows = torch.arange(len(ds))
        batch = ds.batch(rows)
        episode = ds.episode_of_step[ds.indices[rows]]
        for e, lang in zip(episode.tolist(), batch["lang"], strict=True):
            seen[e].add(int(lang[0].item()) // 3)
    assert seen == {0: {0, 2}, 1: {1, 3}}


@pytest.mark.parametrize(
    "bank,choices,match",
    [
        (np.zeros((4, 2)), [[0], [1]], "bank"),
        (np.zeros((4, 3)), [[0]], "at least one"),
        (np.zeros((4, 3)), [[0], []], "at least one"),
        (np.zeros((4, 3)), [[0], [4]], "outside"),
    ],
)
def test_a_bad_phrasing_bank_is_refused(bank, choices, match):
    with pytest.raises(DatasetError, match=match):
        image_dataset(lang_dim=3).resample_lang(bank, choices)


def test_the_drum_resamples_each_count_from_its_training_phrasings_only():
    from app.datasets import _resample_phrasings
    from scenes.drum_instructions import (
        EXTRA_TRAINING_INSTRUCTIONS,
        HELD_OUT_INSTRUCTIONS,
        TRAINING_INSTRUCTIONS,
    )

    class Words:
        """A stand-in sentence encoder: row i of the bank is the sentence's index."""

        def __init__(self):
            self.texts = []

        def encode(self, texts):
            self.texts = list(texts)
            return np.arange(len(texts), dtype=np.float32)[:, None].repeat(4, 1)

    ds = image_dataset(lang_dim=4)
    words = Words()
    _resample_phrasings(ds, "drum", ["hit the drum twice", "strike it 4 times"], words)
    assert not set(words.texts) & {t for ts in HELD_OUT_INSTRUCTIONS.values() for t in ts}
    torch.manual_seed(0)
    drawn = {0: set(), 1: set()}
    for _ in range(60):
        rows = torch.arange(len(ds))
        episode = ds.episode_of_step[ds.indices[rows]]
        for e, lang in zip(episode.tolist(), ds.batch(rows)["lang"], strict=True):
            drawn[e].add(words.texts[int(lang[0])])
    assert drawn[0] == set(TRAINING_INSTRUCTIONS[2] + EXTRA_TRAINING_INSTRUCTIONS[2])
    assert drawn[1] == set(TRAINING_INSTRUCTIONS[4] + EXTRA_TRAINING_INSTRUCTIONS[4])
    with pytest.raises(DatasetError, match="no paraphrase"):
        _resample_phrasings(image_dataset(), "duck", ["scoop the duck", "x"], words)
    with pytest.raises(DatasetError, match="Episode 1"):
        _resample_phrasings(image_dataset(), "drum", ["hit the drum once", "hit it"], words)


# ---- noise on the previous window -----------------------------------------------------------


def test_previous_window_noise_changes_training_only(base):
    plain = DiffControlPolicy.from_base(base)
    noisy = DiffControlPolicy.from_base(base, prev_noise=0.3)
    with torch.no_grad():  # a transition model that reads its previous window
        for p in [*plain.transition.parameters()]:
            p.add_(0.1 * torch.randn_like(p))
    noisy.load_state_dict(plain.state_dict())
    batch = random_batch(plain.config, batch=16)
    batch["image"] = torch.rand(16, 3, SIDE, SIDE)
    losses = {}
    for mode in ("train", "eval"):
        for name, policy in (("plain", plain), ("noisy", noisy)):
            getattr(policy, mode)()
            torch.manual_seed(5)
            losses[mode, name] = policy.compute_loss(batch).item()
    assert losses["train", "plain"] != losses["train", "noisy"]
    assert losses["eval", "plain"] == losses["eval", "noisy"]


@pytest.mark.parametrize("bad", [-0.1, 1.0])
def test_an_impossible_previous_window_noise_is_refused(bad):
    with pytest.raises(ConfigError, match="prev_noise"):
        DiffControlOptions(prev_noise=bad)


# ---- noise on the instruction's embedding ----------------------------------------------------


def test_instruction_noise_moves_the_embedding_on_its_sphere_in_training_only(monkeypatch):
    from policy.diffusion_policy import DiffusionPolicy
    from tests.policy_helpers import trained_like_base

    lang_base = trained_like_base(lang_dim=384)
    plain = DiffControlPolicy.from_base(lang_base)
    noisy = DiffControlPolicy.from_base(lang_base, lang_noise=0.05)
    seen = []
    real = DiffusionPolicy.compute_loss

    def recording(self, batch):
        seen.append(batch["lang"].clone())
        return real(self, batch)

    batch = random_batch(plain.config, batch=16)
    lang = torch.randn(16, 384)
    batch["lang"] = lang / lang.norm(dim=-1, keepdim=True)
    losses = {}
    monkeypatch.setattr(DiffusionPolicy, "compute_loss", recording)  # what the base is handed
    for mode in ("train", "eval"):
        for name, policy in (("plain", plain), ("noisy", noisy)):
            getattr(policy, mode)()
            torch.manual_seed(5)
            losses[mode, name] = policy.compute_loss(batch).item()
    train_plain, train_noisy, eval_plain, eval_noisy = seen
    assert torch.equal(train_plain, batch["lang"]) and torch.equal(eval_noisy, batch["lang"])
    assert torch.equal(eval_plain, batch["lang"])
    moved = torch.nn.functional.cosine_similarity(train_noisy, batch["lang"], dim=-1)
    assert (moved < 0.999).all() and (moved > 0.5).all()  # near, not on, the phrasing
    torch.testing.assert_close(train_noisy.norm(dim=-1), torch.ones(16))  # on the sphere
    assert losses["eval", "plain"] == losses["eval", "noisy"]


@pytest.mark.parametrize("bad", [-0.1, 1.0])
def test_an_impossible_instruction_noise_is_refused(bad):
    with pytest.raises(ConfigError, match="lang_noise"):
        DiffControlOptions(lang_noise=bad)


# ---- previous windows the policy sampled itself ---------------------------------------------


def _moved(dc):
    with torch.no_grad():  # a transition model that reads its previous window
        for p in dc.transition.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return dc


def test_own_previous_windows_are_the_policys_sample_h_steps_earlier(base):
    dc = _moved(DiffControlPolicy.from_base(base))
    ds = image_dataset()
    windows = own_previous_windows(dc, ds, batch_size=7, seed=4)
    assert windows.shape == (len(ds), ds.window, 2)
    step, inside = ds.previous_step(torch.arange(len(ds)))
    recorded = ds.batch(torch.arange(len(ds)))["prev_action"]
    # The first h steps of each episode have no step h earlier: their recorded (padded)
    # previous window stays.
    starts = [0, 12]
    for s in starts:
        assert not inside[s : s + 4].any() and inside[s + 4 :][:4].all()
        assert torch.equal(windows[s : s + 4], recorded[s : s + 4])
    # Elsewhere: what the policy samples at step t - h from that step's observation and
    # recorded previous window (one chunk here, so one generator draws all the noise).
    assert torch.equal(own_previous_windows(dc, ds, batch_size=7, seed=4), windows)  # seeded
    whole = own_previous_windows(dc, ds, batch_size=len(ds), seed=4)

    def sampled_at(steps):
        obs = ds.batch_at(steps)
        prev = obs.pop("prev_action")
        noise = torch.Generator().manual_seed(4 * 1_000_003)
        return dc.sample(obs, prev_action=prev, generator=noise)[:, 0]

    assert torch.allclose(whole[inside], sampled_at(step)[inside], atol=1e-5)
    assert not torch.allclose(whole[inside], sampled_at(ds.indices)[inside], atol=1e-3)
    assert not torch.allclose(whole[inside], recorded[inside], atol=1e-3)


def test_training_batches_take_the_own_previous_windows_at_the_chosen_share(base):
    ds = image_dataset()
    rows = torch.arange(len(ds))
    recorded = ds.batch(rows)["prev_action"]
    own = recorded + 10.0  # unmistakable
    ds.use_own_previous(own, 1.0)
    assert torch.equal(ds.batch(rows)["prev_action"], own)
    ds.use_own_previous(own, 0.0)
    assert torch.equal(ds.batch(rows)["prev_action"], recorded)
    ds.use_own_previous(own, 0.5)
    torch.manual_seed(0)
    shares = []
    for _ in range(40):
        prev = ds.batch(rows)["prev_action"]
        took = (prev == own).all(dim=(1, 2))
        assert (took | (prev == recorded).all(dim=(1, 2))).all()  # one or the other, whole
        shares.append(took.float().mean().item())
    assert 0.4 < np.mean(shares) < 0.6
    # the windows themselves and their actions are untouched
    assert torch.equal(ds.batch(rows)["action"], ds.batch_at(ds.indices[rows])["action"])


@pytest.mark.parametrize(
    "windows, prob, match",
    [
        (torch.zeros(5, 8, 2), 0.5, "should be"),
        (torch.full((21, 8, 2), float("nan")), 0.5, "NaN"),
        (torch.zeros(21, 8, 2), 1.5, "probability"),
    ],
)
def test_bad_own_previous_windows_are_refused(windows, prob, match):
    ds = image_dataset()
    with pytest.raises(DatasetError, match=match):
        ds.use_own_previous(windows, prob)
    assert ds.own_prev is None


def test_own_previous_windows_need_the_datasets_window_and_horizon(base):
    dc = DiffControlPolicy.from_base(base)
    ds = WindowDataset(np.zeros((20, 2), np.float32), np.array([20]), window=8, execution_horizon=2)
    with pytest.raises(ConfigError, match="h=4"):
        own_previous_windows(dc, ds)


# ---- a language projection of the transition model's own ------------------------------------


def test_own_language_starts_as_the_base_reading_and_only_the_transition_reads_it():
    """A new Diff-Control with its own language projection predicts what one without it does
    (the projection starts as a copy of the base's); the projection trains with the transition
    model; changed, it steers the transition model and leaves the base alone."""
    lang_base = trained_like_base(lang_dim=384)
    plain = _moved(DiffControlPolicy.from_base(lang_base))
    own = DiffControlPolicy.from_base(lang_base, own_language=True)
    own.load_state_dict({**own.state_dict(), **plain.state_dict()})  # the same transition model
    assert own.transition.lang.weight.requires_grad
    assert not own.obs_encoder.lang.weight.requires_grad
    assert any(p is own.transition.lang.weight for p in own.trainable_parameters())
    batch = random_batch(own.config, batch=6)
    batch["lang"] = torch.randn(6, 384)
    obs = {k: v for k, v in batch.items() if k not in ("action", "prev_action")}
    for p in (plain, own):
        p.eval()

    def windows(policy, prev=batch["prev_action"]):
        g = torch.Generator().manual_seed(3)
        return policy.sample(obs, prev_action=prev, generator=g, steps=4, sampler="ddim")

    torch.testing.assert_close(windows(own), windows(plain))
    with torch.no_grad():
        own.transition.lang.weight.add_(torch.randn_like(own.transition.lang.weight))
    assert not torch.allclose(windows(own), windows(plain), atol=1e-4)
    # Without a previous window only the base runs: its reading is still the base's own.
    torch.testing.assert_close(windows(own, None), windows(plain, None))


def test_own_language_needs_an_instruction(base):
    with pytest.raises(ConfigError, match="own_language needs a task with an instruction"):
        DiffControlPolicy.from_base(trained_like_base(lang_dim=None), own_language=True)


def test_the_paraphrase_loss_pulls_one_meanings_phrasings_together():
    """With paraphrase_weight the loss adds the projection's spread between two phrasings of
    one meaning over its spread in general; its gradient reaches only the transition model's
    own projection, and it needs own_language."""
    lang_base = trained_like_base(lang_dim=384)
    own = DiffControlPolicy.from_base(lang_base, own_language=True, paraphrase_weight=2.0)
    plain = DiffControlPolicy.from_base(lang_base, own_language=True)
    batch = random_batch(own.config, batch=8)
    meaning = torch.randn(8, 384)
    batch["lang"] = meaning + 0.1 * torch.randn(8, 384)
    same = {**batch, "lang_alt": batch["lang"].clone()}
    apart = {**batch, "lang_alt": meaning + 0.1 * torch.randn(8, 384)}
    own.train(), plain.train()
    assert own.paraphrase_spread(same).item() == 0.0
    spread = own.paraphrase_spread(apart)
    assert 0 < spread.item() < 1  # nearer each other than to the other rows
    torch.manual_seed(2)
    with_pair = own.compute_loss(apart)
    torch.manual_seed(2)
    without = plain.compute_loss(apart)
    torch.testing.assert_close(with_pair, without + 2.0 * spread)
    own.zero_grad()
    own.paraphrase_spread(apart).backward()
    assert own.transition.lang.weight.grad.abs().sum() > 0
    assert own.obs_encoder.lang.weight.grad is None
    with pytest.raises(ConfigError, match="paraphrase_weight"):
        DiffControlOptions(paraphrase_weight=1.0)
