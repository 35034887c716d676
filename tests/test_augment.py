"""Training for a blocked camera: the blocked-view swap every method trains with, and
Diff-Control's blind training of its transition model."""

import json

import numpy as np
import pytest
import torch

from policy.augment import OcclusionAugment, blind_rows, blocked_frames
from policy.checkpoint import load_checkpoint, save_checkpoint
from policy.dataset import WindowDataset
from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from tests.policy_helpers import random_batch, trained_like_base

SIDE = 32
BOARD = 0.37  # the grey a blocked frame shows, in [0, 1]


def frames(n: int, occluded: np.ndarray) -> np.ndarray:
    """(n, SIDE, SIDE, 3) uint8: a different random scene per step, the board where blocked."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (n, SIDE, SIDE, 3), dtype=np.uint8)
    image[occluded] = round(BOARD * 255)
    return image


def image_batch(b: int, occluded_rows: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(b, 3, SIDE, SIDE, generator=g)
    occluded = torch.zeros(b, dtype=torch.bool)
    occluded[:occluded_rows] = True
    image[:occluded_rows] = BOARD
    return {"image": image, "occluded": occluded}


def is_board(image: torch.Tensor) -> torch.Tensor:
    """(B,) True where a (B, 3, H, H) frame is the uniform board."""
    return (image - BOARD).abs().amax(dim=(1, 2, 3)) < 0.01


def test_the_bank_holds_only_recorded_blocked_frames():
    occluded = np.zeros(200, dtype=bool)
    occluded[50:120] = True
    bank = blocked_frames(frames(200, occluded), occluded, bank_size=16)
    assert bank.shape == (16, 3, SIDE, SIDE)
    assert bool(is_board(bank).all())
    assert len(blocked_frames(frames(10, np.zeros(10, bool)), np.zeros(10, bool))) == 0


def test_the_swap_blocks_about_its_share_of_frames_and_flags_them():
    torch.manual_seed(0)
    bank = torch.full((4, 3, SIDE, SIDE), BOARD)
    batch = image_batch(2000, occluded_rows=0)
    out = OcclusionAugment(bank, prob=0.3)(batch)
    swapped = is_board(out["image"])
    assert 0.26 < swapped.float().mean() < 0.34
    assert torch.equal(out["occluded"], swapped)
    # the frames not swapped are untouched
    assert torch.equal(out["image"][~swapped], batch["image"][~swapped])


def test_a_zero_swap_leaves_the_batch_as_it_was():
    batch = image_batch(64, occluded_rows=5)
    out = OcclusionAugment(torch.full((1, 3, SIDE, SIDE), BOARD), prob=0.0)(batch)
    assert torch.equal(out["image"], batch["image"])
    assert torch.equal(out["occluded"], batch["occluded"])


def test_bad_swap_settings_are_refused_with_a_sentence():
    with pytest.raises(ConfigError, match=r"probability should be in \[0, 1\)"):
        OcclusionAugment(torch.zeros(1, 3, SIDE, SIDE), prob=1.5)
    with pytest.raises(ConfigError, match="non-empty"):
        OcclusionAugment(torch.zeros(0, 3, SIDE, SIDE), prob=0.1)


def test_the_dataset_passes_recorded_occlusion_and_applies_the_swap():
    n = 60
    occluded = np.zeros(n, dtype=bool)
    occluded[10:20] = True
    image = frames(n, occluded)
    args = (np.zeros((n, 2), np.float32), np.array([30, 60]), 8, 4)
    plain = WindowDataset(*args, image=image, occluded=occluded)
    batch = plain.batch(torch.arange(n))
    assert torch.equal(batch["occluded"], torch.from_numpy(occluded))
    torch.manual_seed(0)
    bank = blocked_frames(image, occluded)
    swapped = WindowDataset(
        *args, image=image, occluded=occluded, augment=OcclusionAugment(bank, 0.5)
    )
    out = swapped.batch(torch.arange(n))
    assert out["occluded"].sum() > occluded.sum()
    assert bool(is_board(out["image"][out["occluded"]]).all())


def test_blind_rows_show_a_blocked_frame_the_batch_holds():
    torch.manual_seed(0)
    batch = image_batch(1000, occluded_rows=10)
    out = blind_rows(batch, 0.5)
    blocked = is_board(out["image"])
    assert 0.45 < blocked.float().mean() < 0.55
    assert torch.equal(out["occluded"], blocked)
    # without a blocked frame in the batch nothing is invented
    clean = image_batch(100, occluded_rows=0)
    assert blind_rows(clean, 0.5) is clean


# ---- Diff-Control's option ----------------------------------------------------------------


@pytest.fixture
def base():
    return trained_like_base(action_dim=2, state_dim=3, image_size=SIDE, vision_width=8)


def dc_batch(config, b=200):
    batch = random_batch(config, batch=b)
    batch.update(image_batch(b, occluded_rows=4))
    return batch


def seen_images(policy, batch) -> torch.Tensor:
    """The frames the policy's loss encodes."""
    seen = []
    handle = policy.obs_encoder.vision.register_forward_pre_hook(
        lambda module, args: seen.append(args[0].detach().clone())
    )
    try:
        policy.compute_loss(batch)
    finally:
        handle.remove()
    return seen[0]


def test_blind_training_shows_the_transition_model_the_blocked_view(base):
    dc = DiffControlPolicy.from_base(base, blind_transition_prob=0.6)
    batch = dc_batch(dc.config)
    torch.manual_seed(0)
    dc.train()
    share = is_board(seen_images(dc, batch)).float().mean()
    assert 0.5 < share < 0.7
    dc.eval()  # inference and evaluation see the frames as they are
    assert is_board(seen_images(dc, batch)).sum() == 4


def test_without_the_option_diff_control_trains_on_its_own_frames(base):
    dc = DiffControlPolicy.from_base(base)
    assert dc.options.blind_transition_prob == 0.0
    dc.train()
    assert is_board(seen_images(dc, dc_batch(dc.config))).sum() == 4


def test_blind_training_keeps_diff_control_equal_to_its_base_at_initialisation(base):
    dc = DiffControlPolicy.from_base(base, blind_transition_prob=0.5)
    obs = {"state": torch.randn(3, 3), "image": torch.rand(3, 3, SIDE, SIDE)}
    x, t = torch.randn(3, 8, 2), torch.randint(0, 20, (3,))
    eps_base = base.predict_noise(x, t, base.encode_obs(obs))
    eps_dc = dc.predict_noise(x, t, dc.encode_obs(obs), torch.randn(3, 8, 2))
    assert torch.equal(eps_base, eps_dc)


def test_the_option_is_saved_and_old_checkpoints_load_without_it(base, tmp_path):
    dc = DiffControlPolicy.from_base(base, blind_transition_prob=0.5)
    save_checkpoint(tmp_path / "new", dc, training_steps=1, dataset_fingerprint="x")
    assert load_checkpoint(tmp_path / "new").options.blind_transition_prob == 0.5
    # a checkpoint written before the option existed has no such key: it reads as 0
    save_checkpoint(tmp_path / "old", DiffControlPolicy.from_base(base), 1, "x")
    path = tmp_path / "old" / "config.json"
    meta = json.loads(path.read_text())
    meta["config"]["method_options"].pop("blind_transition_prob", None)
    path.write_text(json.dumps(meta))
    old = load_checkpoint(tmp_path / "old")
    assert old.options.blind_transition_prob == 0.0


def test_an_impossible_blind_share_is_refused(base):
    with pytest.raises(ConfigError, match="blind_transition_prob"):
        DiffControlPolicy.from_base(base, blind_transition_prob=1.0)
