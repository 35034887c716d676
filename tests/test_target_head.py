"""The diffusion base's auxiliary target head (`DiffusionOptions.target_weight`)."""

from __future__ import annotations

import pytest
import torch

from policy.config import PolicyConfig
from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from policy.registry import build_policy

TINY_UNET = {"down_dims": [16, 32], "kernel_size": 3, "n_groups": 8, "step_embed_dim": 16}
LOW = torch.tensor([0.2, -0.4, 0.05, -3.1, -0.2, -1.0, 0.0])
HIGH = torch.tensor([0.7, 0.4, 0.6, 3.1, 0.2, 1.0, 1.0])


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_base(target_weight: float = 1.0, image_size: int | None = 32, seed: int = 0):
    torch.manual_seed(seed)
    options = {"unet": dict(TINY_UNET), "num_train_timesteps": 20, "inference_steps": 3,
               "target_weight": target_weight}  # fmt: skip
    config = PolicyConfig(
        method="diffusion_policy", task="duck", action_dim=7, window=8, execution_horizon=4,
        state_dim=7, image_size=image_size, lang_dim=384, vision_width=8,
        image_features=16, method_options=options,
    )  # fmt: skip
    policy = build_policy(config)
    policy.fit_normalizers(torch.stack([LOW, HIGH]), torch.stack([LOW, HIGH]))
    return policy


def make_batch(size: int = 6, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def poses(*shape):
        return LOW + (HIGH - LOW) * torch.rand(*shape, 7, generator=g)

    return {
        "action": poses(size, 8),
        "state": poses(size),
        "lang": torch.nn.functional.normalize(torch.randn(size, 384, generator=g), dim=-1),
        "image": torch.rand(size, 3, 32, 32, generator=g),
        "target_pos": poses(size)[:, :3],
        "occluded": torch.tensor([False, True] * (size // 2)),
    }


def _loss(policy, batch, seed: int = 3) -> torch.Tensor:
    torch.manual_seed(seed)  # the same noise and diffusion steps for every call
    return policy.compute_loss(batch)


def test_the_head_adds_its_weighted_mse_over_the_frames_that_see() -> None:
    policy = make_base(target_weight=2.0).train()
    batch = make_batch()
    plain = make_base(target_weight=0.0).train()
    assert plain.target_head is None
    plain.load_state_dict(
        {k: v for k, v in policy.state_dict().items() if not k.startswith("target_head.")}
    )
    feature = policy.encode_obs(batch)
    expected = 2.0 * policy.target_loss(batch, feature, 6)
    torch.testing.assert_close(_loss(policy, batch) - _loss(plain, batch), expected)
    # by hand: the head's reading against the normalised label, on the unblocked rows only
    read = policy.target_head(policy.obs_encoder.image_part(feature))
    label = policy.normalize_position(batch["target_pos"])
    sees = ~batch["occluded"]
    by_hand = ((read - label) ** 2).mean(-1)[sees].mean()
    torch.testing.assert_close(policy.target_loss(batch, feature, 6), by_hand)
    # a blocked frame's label changes nothing; a seen frame's does
    moved = dict(batch, target_pos=batch["target_pos"].clone())
    moved["target_pos"][1] += 0.3
    torch.testing.assert_close(_loss(policy, moved), _loss(policy, batch))
    moved["target_pos"][0] += 0.3
    assert not torch.allclose(_loss(policy, moved), _loss(policy, batch))


def test_a_batch_of_blocked_frames_only_keeps_the_head_in_the_graph_with_no_gradient() -> None:
    policy = make_base().train()
    batch = dict(make_batch(), occluded=torch.ones(6, dtype=torch.bool))
    policy.zero_grad()
    policy.compute_loss(batch).backward()
    weight = policy.target_head.weight
    assert weight.grad is not None and weight.grad.abs().sum() == 0  # DDP: used, not trained
    policy.zero_grad()
    policy.compute_loss(make_batch()).backward()
    assert weight.grad.abs().sum() > 0


def test_training_the_head_teaches_the_image_features_where_the_target_is() -> None:
    """The loss reaches the image encoder: a few steps bring predict_target (metres) nearer
    the labels of the frames that see."""
    policy = make_base(target_weight=5.0).train()
    batch = dict(make_batch(), occluded=torch.zeros(6, dtype=torch.bool))
    obs = {k: batch[k] for k in ("state", "image", "lang")}
    before = (policy.predict_target(obs) - batch["target_pos"]).norm(dim=-1).mean()
    encoder_before = [p.clone() for p in policy.obs_encoder.vision.parameters()]
    optimiser = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for step in range(40):
        optimiser.zero_grad()
        _loss(policy, batch, seed=step).backward()
        optimiser.step()
    after = (policy.predict_target(obs) - batch["target_pos"]).norm(dim=-1).mean()
    assert policy.predict_target(obs).shape == (6, 3)
    assert after < 0.5 * before
    encoder_after = list(policy.obs_encoder.vision.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(encoder_before, encoder_after, strict=True))


def test_diff_controls_stage_two_keeps_the_bases_head_frozen_and_adds_no_loss() -> None:
    base = make_base(target_weight=1.0)
    policy = DiffControlPolicy.from_base(base).train()
    assert torch.equal(policy.target_head.weight, base.target_head.weight)
    assert not policy.target_head.weight.requires_grad
    batch = make_batch()
    batch["prev_action"] = batch["action"].roll(1, dims=0)
    # labels stage two never reads: NaN would be refused if it did
    unread = dict(batch, target_pos=torch.full((6, 3), float("nan")))
    torch.testing.assert_close(_loss(policy, unread), _loss(policy, batch))


def test_target_weight_zero_is_the_plain_diffusion_policy_and_bad_values_are_refused() -> None:
    assert make_base(target_weight=0.0).target_head is None
    keys = set(make_base(target_weight=0.0).state_dict())
    assert not any(k.startswith("target_head.") for k in keys)  # shipped checkpoints load
    for bad in (-1.0, float("nan"), float("inf"), True):
        with pytest.raises(ConfigError, match="target_weight"):
            make_base(target_weight=bad)
    with pytest.raises(ConfigError, match="camera"):
        make_base(image_size=None)
    policy = make_base()
    batch = make_batch()
    with pytest.raises(ConfigError, match="target_pos"):
        policy.compute_loss({k: v for k, v in batch.items() if k != "target_pos"})
    with pytest.raises(ConfigError, match="target_pos"):
        policy.compute_loss(dict(batch, target_pos=torch.zeros(6, 2)))
    with pytest.raises(ConfigError, match="NaN"):
        policy.compute_loss(dict(batch, target_pos=torch.full((6, 3), float("nan"))))
    with pytest.raises(ConfigError, match="no target head"):
        make_base(target_weight=0.0).predict_target(
            {k: batch[k] for k in ("state", "image", "lang")}
        )
