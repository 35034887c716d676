"""The three regression baselines: Image-BC (BC-Z), BC-Z LSTM and ModAttn."""

from __future__ import annotations

import pytest
import torch

from policy.config import PolicyConfig
from policy.errors import ConfigError
from policy.registry import build_policy

BASELINES = ("image_bc", "bcz_lstm", "modattn")
# Small networks so that a few dozen optimiser steps run in seconds on a shared CPU.
TINY = {
    "image_bc": {"image_dim": 32, "film_dim": 16, "hidden_dim": 64},
    "bcz_lstm": {"image_dim": 32, "film_dim": 16, "hidden_dim": 64, "lstm_hidden": 16},
    "modattn": {"embed_dim": 32, "num_heads": 2, "num_layers": 2, "aux_layer": 1,
                "ffn_dim": 64, "hidden_dim": 64},
}  # fmt: skip
ACTION_LOW = torch.tensor([0.2, -0.4, 0.05, -3.1, -0.2, -1.0, 0.0])
ACTION_HIGH = torch.tensor([0.7, 0.4, 0.6, 3.1, 0.2, 1.0, 1.0])


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks: one thread is as fast alone and far faster on a shared, busy CPU
    (two OpenMP threads waiting for each other on an oversubscribed machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_policy(method: str, tiny: bool = True, image_size: int | None = 32, window: int = 8):
    torch.manual_seed(0)
    config = PolicyConfig(
        method=method,
        task="duck",
        action_dim=7,
        window=window,
        execution_horizon=window // 2,
        state_dim=7,
        image_size=image_size,
        lang_dim=384,
        vision_width=8 if tiny else 32,
        method_options=dict(TINY[method]) if tiny else {},
    )
    policy = build_policy(config)
    policy.fit_normalizers(
        torch.stack([ACTION_LOW, ACTION_HIGH]), torch.stack([ACTION_LOW, ACTION_HIGH])
    )
    return policy


def make_batch(policy, batch_size: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    span = ACTION_HIGH - ACTION_LOW

    def actions(*shape):
        return ACTION_LOW + span * torch.rand(*shape, cfg.action_dim, generator=g)

    batch = {
        "action": actions(batch_size, cfg.window),
        "prev_action": actions(batch_size, cfg.window),
        "state": actions(batch_size),
        "lang": torch.nn.functional.normalize(torch.randn(batch_size, 384, generator=g), dim=-1),
        "target_pos": actions(batch_size)[:, :3],
        "ee_pos": actions(batch_size)[:, :3],
    }
    if cfg.image_size is not None:
        size = cfg.image_size
        batch["image"] = torch.rand(batch_size, 3, size, size, generator=g)
    return batch


def obs_of(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: batch[k] for k in ("state", "image", "lang") if k in batch}


@pytest.mark.parametrize(
    "method, image_size",
    [("image_bc", 96), ("image_bc", 224), ("bcz_lstm", 96), ("modattn", 96), ("modattn", 224)],
)
def test_default_network_samples_windows_in_raw_units(method: str, image_size: int) -> None:
    policy = make_policy(method, tiny=False, image_size=image_size, window=24).eval()
    obs = obs_of(make_batch(policy, batch_size=2))
    prev = make_batch(policy, batch_size=2)["prev_action"]
    windows = policy.sample(obs, num_samples=3, prev_action=prev)
    assert windows.shape == (2, 3, 24, 7)
    assert torch.isfinite(windows).all()
    assert (windows >= ACTION_LOW - 1e-5).all() and (windows <= ACTION_HIGH + 1e-5).all()
    # deterministic: the N samples of one observation are the same window
    torch.testing.assert_close(windows[:, 0], windows[:, 2])
    assert not policy.stochastic
    # shipped checkpoints are float16 and must stay under 10 MB
    assert sum(p.numel() for p in policy.parameters()) * 2 < 10e6


@pytest.mark.parametrize("method", BASELINES)
def test_loss_falls_when_overfitting_a_small_batch(method: str) -> None:
    policy = make_policy(method).train()
    batch = make_batch(policy, batch_size=4)
    optimiser = torch.optim.Adam(policy.trainable_parameters(), lr=1e-3)
    first = policy.compute_loss(batch)
    assert first.ndim == 0 and torch.isfinite(first)
    for _ in range(40):
        optimiser.zero_grad()
        loss = policy(batch)
        loss.backward()
        optimiser.step()
    assert policy.compute_loss(batch).item() < 0.5 * first.item()


@pytest.mark.parametrize("method", ["image_bc", "bcz_lstm"])
def test_without_a_camera_the_vision_branch_is_dropped(method: str) -> None:
    torch.manual_seed(0)
    config = PolicyConfig(method=method, task="cosine", action_dim=1, window=16, state_dim=1)
    policy = build_policy(config)
    policy.fit_normalizers(torch.linspace(-1, 1, 50)[:, None], torch.linspace(-1, 1, 50)[:, None])
    assert not any(isinstance(m, torch.nn.Conv2d) for m in policy.modules())
    batch = {"action": torch.rand(3, 16, 1), "prev_action": torch.rand(3, 16, 1),
             "state": torch.rand(3, 1)}  # fmt: skip
    assert torch.isfinite(policy.compute_loss(batch))
    out = policy.sample({"state": batch["state"]}, num_samples=2, prev_action=batch["prev_action"])
    assert out.shape == (3, 2, 16, 1)


def test_modattn_needs_a_camera() -> None:
    with pytest.raises(ConfigError, match="camera image"):
        build_policy(PolicyConfig(method="modattn", task="cosine", action_dim=1, state_dim=1))


def test_bcz_lstm_reads_the_previous_window_and_image_bc_does_not() -> None:
    for method, uses in (("bcz_lstm", True), ("image_bc", False)):
        policy = make_policy(method).eval()
        assert policy.uses_history is uses
        obs = obs_of(make_batch(policy))
        prev_a, prev_b = (
            make_batch(policy, seed=1)["prev_action"],
            make_batch(policy, seed=2)["prev_action"],
        )
        a = policy.sample(obs, prev_action=prev_a)
        b = policy.sample(obs, prev_action=prev_b)
        start = policy.sample(obs, prev_action=None)
        if uses:
            assert not torch.allclose(a, b)
            assert not torch.allclose(a, start)
        else:
            torch.testing.assert_close(a, b)
            torch.testing.assert_close(a, start)


def test_bcz_lstm_trains_its_no_history_vector() -> None:
    policy = make_policy("bcz_lstm", tiny=True).train()
    policy.options.history_dropout = 1.0 - 1e-9  # every sample takes the "no history" path
    policy.compute_loss(make_batch(policy)).backward()
    assert policy.no_history.grad is not None and policy.no_history.grad.abs().sum() > 0


def test_modattn_supervises_its_position_modules_when_labels_are_present() -> None:
    policy = make_policy("modattn").train()
    batch = make_batch(policy)
    terms = policy.loss_terms(batch)
    assert set(terms) == {"action", "target", "ee", "displacement"}
    with_labels = policy.compute_loss(batch)
    torch.testing.assert_close(with_labels, sum(terms.values()))

    unlabelled = {k: v for k, v in batch.items() if k not in ("target_pos", "ee_pos")}
    assert set(policy.loss_terms(unlabelled)) == {"action"}
    policy.zero_grad()
    policy.compute_loss(unlabelled).backward()
    target_head = policy.heads["target"][-1].weight
    # still in the graph (DDP needs every parameter used) but not trained
    assert target_head.grad is not None and target_head.grad.abs().sum() == 0
    policy.zero_grad()
    policy.compute_loss(batch).backward()
    assert target_head.grad.abs().sum() > 0

    # learning the aux task moves the predicted target (raw metres) towards the label
    optimiser = torch.optim.Adam(policy.parameters(), lr=1e-3)
    with torch.no_grad():
        before = policy.loss_terms(batch)["target"]
    for _ in range(30):
        optimiser.zero_grad()
        policy.compute_loss(batch).backward()
        optimiser.step()
    with torch.no_grad():
        after = policy.loss_terms(batch)["target"]
    assert after < 0.5 * before


@pytest.mark.parametrize("method", BASELINES)
def test_bad_batches_give_config_errors(method: str) -> None:
    policy = make_policy(method)
    batch = make_batch(policy, batch_size=2)
    for key in ("image", "state", "lang", "action"):
        with pytest.raises(ConfigError, match=key):
            policy.compute_loss({k: v for k, v in batch.items() if k != key})
    with pytest.raises(ConfigError, match="state"):
        policy.compute_loss({**batch, "state": torch.zeros(2, 6)})
    with pytest.raises(ConfigError, match="action"):
        policy.compute_loss({**batch, "action": torch.zeros(2, 5, 7)})
    with pytest.raises(ConfigError, match="NaN"):
        policy.compute_loss({**batch, "state": torch.full((2, 7), float("nan"))})
    with pytest.raises(ConfigError, match="image"):
        policy.sample({**obs_of(batch), "image": torch.rand(2, 32, 32, 3)})
    with pytest.raises(ConfigError, match="num_samples"):
        policy.sample(obs_of(batch), num_samples=0)


def test_history_and_label_shapes_are_checked() -> None:
    lstm = make_policy("bcz_lstm")
    batch = make_batch(lstm, batch_size=2)
    with pytest.raises(ConfigError, match="prev_action"):
        lstm.compute_loss({k: v for k, v in batch.items() if k != "prev_action"})
    with pytest.raises(ConfigError, match="prev_action"):
        lstm.sample(obs_of(batch), prev_action=torch.zeros(2, 3, 7))
    modattn = make_policy("modattn")
    with pytest.raises(ConfigError, match="target_pos"):
        modattn.compute_loss({**batch, "target_pos": torch.zeros(2, 2)})


@pytest.mark.parametrize(
    "method, options, field",
    [
        ("image_bc", {"hidden_dim": 0}, "hidden_dim"),
        ("image_bc", {"huber_delta": -1.0}, "huber_delta"),
        ("image_bc", {"widht": 3}, "widht"),
        ("bcz_lstm", {"history_dropout": 1.5}, "history_dropout"),
        ("bcz_lstm", {"lstm_hidden": 0}, "lstm_hidden"),
        ("modattn", {"embed_dim": 30, "num_heads": 4}, "num_heads"),
        ("modattn", {"aux_layer": 5}, "aux_layer"),
        ("modattn", {"token_stage": 7}, "token_stage"),
        ("modattn", {"aux_weight": -1.0}, "aux_weight"),
    ],
)
def test_impossible_options_name_the_field(method: str, options: dict, field: str) -> None:
    # The config parses its method's options, so it fails before any network is built.
    with pytest.raises(ConfigError, match=field):
        PolicyConfig(
            method=method, task="duck", action_dim=7, state_dim=7, image_size=32, lang_dim=384,
            vision_width=8, method_options=options,
        )  # fmt: skip
