"""Bidirectional Decoding: which candidate it keeps, and that it runs like any other method."""

import numpy as np
import pytest
import torch

from policy.base import Policy
from policy.bid import BidOptions, BidPolicy, backward_coherence, forward_contrast
from policy.errors import ConfigError
from policy.runner import WindowExecutor
from tests.policy_helpers import tiny_config, tiny_policy

W, H = 8, 4  # window and execution horizon of the tiny config: the overlap is W - H = 4 steps
OBS = {"state": torch.zeros(1, 1)}


class FixedSamples(Policy):
    """A 'policy' whose samples are given: candidates (N, W, 1), returned in that order."""

    stochastic = True

    def __init__(self, candidates: np.ndarray) -> None:
        super().__init__(tiny_config(window=W, horizon=H))
        # Statistics [-1, 1] (BID measures raw units; the normaliser is never used on them).
        self.fit_normalizers(np.array([[-1.0], [1.0]]), np.array([[-1.0], [1.0]]))
        self.candidates = torch.as_tensor(candidates, dtype=torch.float32)

    def compute_loss(self, batch):
        raise NotImplementedError

    def sample(self, obs, num_samples=1, prev_action=None, generator=None, **kwargs):
        assert num_samples == len(self.candidates)
        return self.candidates[None]


def prev_window(tail: float = 0.0) -> torch.Tensor:
    """(1, W, 1): a previous window whose unexecuted tail (steps H..W-1) is `tail`."""
    window = torch.full((1, W, 1), 7.0)  # the executed head must not matter
    window[:, H:] = tail
    return window


def candidate(deviations: list[float], tail_value: float = 0.0) -> np.ndarray:
    """(W, 1): a window whose first W - H steps deviate from the tail by `deviations`; the
    steps after the overlap are `tail_value` (backward coherence must not read them)."""
    window = np.full((W, 1), tail_value, dtype=np.float32)
    window[: W - H, 0] = deviations
    return window


def bid(candidates, weak=None, **options) -> BidPolicy:
    options = {"candidates": len(candidates), "keep": len(candidates), **options}
    weak_policy = None if weak is None else FixedSamples(np.stack(weak))
    return BidPolicy(FixedSamples(np.stack(candidates)), weak_policy, BidOptions(**options))


def test_the_chosen_window_is_the_candidate_closest_to_the_previous_window():
    candidates = [
        candidate([0.3, 0.3, 0.3, 0.3], tail_value=0.0),
        candidate([0.1, 0.1, 0.1, 0.1], tail_value=5.0),  # closest over the overlap
        candidate([-0.2, 0.2, -0.2, 0.2], tail_value=0.0),
        candidate([0.0, 0.0, 0.0, 0.9], tail_value=0.0),
    ]
    policy = bid(candidates, forward_contrast=False, beta=0.99)
    chosen = policy.sample(OBS, prev_action=prev_window())[0, 0]
    assert torch.equal(chosen, torch.as_tensor(candidates[1]))
    decision = policy.last_decision
    assert decision.chosen.item() == 1
    # distances: mean per-step deviation, weighted; the ranking follows them
    assert decision.order[0].tolist() == decision.backward[0].argsort().tolist()
    assert decision.backward[0, 1] == pytest.approx(0.1, rel=1e-5)


def test_only_the_k_closest_candidates_are_kept_and_the_rest_follow_them():
    candidates = [candidate([d] * 4) for d in (0.4, 0.1, 0.3, 0.2, 0.5)]
    policy = bid(candidates, keep=2, forward_contrast=False)
    chosen = policy.sample(OBS, prev_action=prev_window())[0, 0]
    assert torch.equal(chosen, torch.as_tensor(candidates[1]))
    assert policy.last_decision.kept[0].tolist() == [1, 3]
    assert policy.last_decision.order[0].tolist() == [1, 3, 2, 0, 4]
    assert torch.isinf(policy.last_decision.score[0, [0, 2, 4]]).all()


def test_a_deviation_at_the_start_of_the_overlap_counts_more_than_one_at_its_end():
    # The overlap's first step is the action about to be executed: it weighs beta**0, the
    # last one beta**(W - H - 1) (the reference's weights beta**i over the prior's steps).
    early = candidate([0.5, 0.0, 0.0, 0.0])
    late = candidate([0.0, 0.0, 0.0, 0.5])
    beta = 0.5
    dist = backward_coherence(
        torch.as_tensor(np.stack([early, late]))[None], prev_window(), H, beta
    )[0]
    assert dist[0] > dist[1]
    assert (dist[1] / dist[0]).item() == pytest.approx(beta ** (W - H - 1), rel=1e-5)
    policy = bid([early, late], forward_contrast=False, beta=beta)
    policy.sample(OBS, prev_action=prev_window())
    assert policy.last_decision.chosen.item() == 1
    # beta = 1 weighs every step alike: the two are equally far
    flat = backward_coherence(torch.as_tensor(np.stack([early, late]))[None], prev_window(), H, 1.0)
    assert flat[0, 0].item() == pytest.approx(flat[0, 1].item())


def test_forward_contrast_picks_away_from_the_weak_models_samples():
    # Two modes among the candidates, equally coherent with the previous window (tail 0) and
    # equally dense; the weak model's samples sit on one of them.
    up = [np.full((W, 1), 0.5 + e, np.float32) for e in (0.0, 0.02)]
    down = [np.full((W, 1), -0.5 - e, np.float32) for e in (0.0, 0.02)]
    for weak_mode, expect in ((down, "up"), (up, "down")):
        weak = [w + d for w in weak_mode for d in (0.01, -0.01)]
        policy = bid(up + down, weak=weak, forward_contrast=True)
        chosen = policy.sample(OBS, prev_action=prev_window())[0, 0]
        assert (chosen.mean().item() > 0) == (expect == "up")
    # Without the weak model nothing separates the modes but the positive term, which is
    # symmetric here; the negative term alone decided above.
    pos = forward_contrast(torch.as_tensor(np.stack(up + down))[None], None)
    assert pos[0, 0].item() == pytest.approx(pos[0, 2].item())


def test_forward_contrast_prefers_the_dense_mode_of_the_strong_samples():
    dense = [np.full((W, 1), 0.5 + e, np.float32) for e in (0.0, 0.01, 0.02)]
    lone = [np.full((W, 1), -0.5, np.float32)]
    policy = bid(lone + dense, forward_contrast=True)
    policy.sample(OBS)  # the first window: forward contrast over all candidates
    assert policy.last_decision.chosen.item() == 2  # the middle of the dense mode


def test_the_first_window_without_forward_contrast_is_plain_sampling():
    dp = tiny_policy(seed=1)
    obs = {"state": np.array([0.2], dtype=np.float32)}
    plain = WindowExecutor(dp, seed=5)
    decoded = WindowExecutor(BidPolicy(dp, None, BidOptions(forward_contrast=False)), seed=5)
    assert np.array_equal(decoded.act(obs), plain.act(obs))
    # From the second window on BID chooses among its candidates.
    second = decoded.act(obs)
    assert not np.array_equal(second, plain.act(obs))
    assert decoded.policy.last_decision.candidates.shape == (1, 15, W, 1)


def test_bid_runs_in_the_window_executor_reproducibly_and_keeps_what_it_chose():
    strong, weak = tiny_policy(seed=1), tiny_policy(seed=2)
    obs = {"state": np.array([0.2], dtype=np.float32)}

    def episode():
        ex = WindowExecutor(BidPolicy(strong, weak, BidOptions(candidates=6, keep=3)), seed=9)
        out = []
        for _ in range(3):
            actions = ex.act(obs)
            decision = ex.policy.last_decision
            chosen = decision.candidates[0, decision.chosen[0]].numpy()
            assert np.array_equal(ex.last_window, chosen)
            assert np.array_equal(actions, chosen[:H])
            assert decision.candidates.shape == decision.weak.shape == (1, 6, W, 1)
            out.append((actions, decision.order.clone()))
        return out

    first, again = episode(), episode()
    for (a1, o1), (a2, o2) in zip(first, again, strict=True):
        assert np.array_equal(a1, a2) and torch.equal(o1, o2)


def test_several_samples_are_independent_decisions_each_among_its_own_candidates():
    policy = BidPolicy(tiny_policy(seed=1), None, BidOptions(candidates=6, keep=3))
    g = torch.Generator().manual_seed(0)
    windows = policy.sample(OBS, num_samples=4, prev_action=prev_window(0.3), generator=g)
    assert windows.shape == (1, 4, W, 1)
    decision = policy.last_decision
    assert decision.candidates.shape == (4, 6, W, 1)
    for j in range(4):
        assert torch.equal(windows[0, j], decision.candidates[j, decision.chosen[j]])
    assert not torch.equal(windows[0, 0], windows[0, 1])


@pytest.mark.parametrize(
    "options, match",
    [
        ({"candidates": 0}, "candidates"),
        ({"candidates": 4, "keep": 5}, "keep"),
        ({"beta": 0.0}, "beta"),
    ],
)
def test_impossible_options_are_refused_with_the_field_named(options, match):
    with pytest.raises(ConfigError, match=match):
        BidOptions(**options)


def test_a_weak_model_of_another_shape_is_refused():
    with pytest.raises(ConfigError, match="window"):
        BidPolicy(tiny_policy(seed=1), tiny_policy(seed=2, window=16, horizon=8))


def test_bid_loads_from_diffusion_policy_checkpoints_and_names_a_wrong_one(tmp_path):
    from policy.bid import load_bid
    from policy.checkpoint import save_checkpoint
    from policy.diff_control import DiffControlPolicy
    from policy.errors import CheckpointError

    save_checkpoint(tmp_path / "late", tiny_policy(seed=1), training_steps=100)
    save_checkpoint(tmp_path / "early", tiny_policy(seed=2), training_steps=20)
    save_checkpoint(tmp_path / "dc", DiffControlPolicy.from_base(tiny_policy(seed=1)))
    policy = load_bid(tmp_path / "late", tmp_path / "early", BidOptions(candidates=4, keep=2))
    assert policy.weak.checkpoint_meta["training_steps"] == 20
    windows = policy.sample({"state": torch.zeros(1, 1)}, prev_action=torch.zeros(1, W, 1))
    assert windows.shape == (1, 1, W, 1)
    with pytest.raises(CheckpointError, match="diff_control"):
        load_bid(tmp_path / "late", tmp_path / "dc")


def test_the_app_runs_bid_on_the_tasks_diffusion_policy_with_its_early_checkpoint_if_shipped(
    tmp_path, monkeypatch
):
    from app.checkpoints import available_methods, load_executor
    from policy.checkpoint import save_checkpoint

    monkeypatch.setenv("DIFFCONTROL_ASSETS", str(tmp_path))
    dp_dir = tmp_path / "checkpoints" / "cosine" / "diffusion_policy"
    assert available_methods("cosine")["bid"] is not None  # no Diffusion Policy, no BID
    save_checkpoint(dp_dir, tiny_policy(seed=1), training_steps=100)
    assert available_methods("cosine")["bid"] is None
    ex = load_executor("cosine", "bid")
    assert ex.method == "bid" and ex.policy.weak is None
    assert not ex.policy.options.forward_contrast  # nothing to contrast with
    save_checkpoint(dp_dir / "early", tiny_policy(seed=2), training_steps=20)
    ex = load_executor("cosine", "bid")
    assert ex.policy.options.forward_contrast
    assert ex.policy.weak.checkpoint_meta["training_steps"] == 20


def test_bid_can_draw_its_candidates_from_the_policies_fast_samplers():
    from policy.fast import make_fast

    strong, weak = tiny_policy(seed=1), tiny_policy(seed=2)
    options = BidOptions(candidates=6, keep=3)
    eager = BidPolicy(strong, weak, options)
    samplers = tuple(make_fast(p, backend="torch") for p in (strong, weak))
    fast = BidPolicy(strong, weak, options, samplers=samplers)
    assert eager.backend == "eager" and fast.backend == "torch"
    obs = {"state": np.array([0.2], dtype=np.float32)}
    a, b = WindowExecutor(eager, seed=3), WindowExecutor(fast, seed=3)
    for _ in range(3):  # the same windows up to float rounding, so the same decisions
        assert np.allclose(a.act(obs), b.act(obs), atol=1e-4)
        assert torch.equal(a.policy.last_decision.order, b.policy.last_decision.order)
    # and the candidates are the samplers', not the policies' own
    given = FixedSamples(np.stack([candidate([0.1] * 4), candidate([0.5] * 4)]))
    policy = BidPolicy(strong, None, BidOptions(candidates=2, keep=2), samplers=(given, None))
    chosen = policy.sample(OBS, prev_action=prev_window())[0, 0]
    assert torch.equal(chosen, torch.as_tensor(candidate([0.1] * 4)))
