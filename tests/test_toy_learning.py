"""Learning on the toy inside the test: a stateless policy splits between the two directions
at an ambiguous observation, Diff-Control follows its history."""

import torch

from policy.dataset import WindowDataset
from policy.diff_control import DiffControlPolicy
from policy.runner import WindowExecutor
from policy.train import TrainConfig, train
from scenes import cosine
from tests.policy_helpers import tiny_config


def test_diffusion_policy_is_bimodal_and_diff_control_picks_the_true_direction(tmp_path):
    toy = cosine.CosineConfig(window=8, execution_horizon=4)
    arrays = cosine.episodes(64, seed=0, config=toy)
    ds = WindowDataset(
        arrays["action"],
        arrays["episode_ends"],
        8,
        4,
        state=arrays["state"],
        full_windows_only=True,
    )
    torch.manual_seed(0)
    from policy.registry import build_policy

    base = build_policy(
        tiny_config(method_options={"num_train_timesteps": 50, "inference_steps": 10})
    )
    base.fit_normalizers(arrays["action"], arrays["state"])
    cfg = TrainConfig(steps=500, batch_size=64, lr=3e-3, warmup_steps=20, checkpoint_every=500)
    train(base, ds, cfg, tmp_path / "dp", progress=False)
    dc = DiffControlPolicy.from_base(base)
    train(dc, ds, cfg, tmp_path / "dc", progress=False)

    # A stateless policy averages 0.5 correct over the test states, whose values come in
    # pairs (one on each branch); only a policy that uses its history can pass 0.9.
    dp_m = evaluate_small(WindowExecutor(base, seed=0), toy)
    dc_m = evaluate_small(WindowExecutor(dc, seed=0), toy)
    # A stateless policy cannot beat chance on direction: both branches get samples.
    assert dp_m["mode_split"] > 0.2, dp_m
    assert dp_m["correct_mode_rate"] < 0.8, dp_m
    # Conditioned on its previous window, Diff-Control takes the true branch.
    assert dc_m["correct_mode_rate"] > 0.9, dc_m


def evaluate_small(executor, toy):
    """correct_mode_rate and mode_split at the toy's test states, with a W = 8, h = 4 history."""
    import numpy as np

    correct, minority = [], []
    for phase in cosine.eval_phases(8):
        obs = {"state": np.array([cosine.curve(phase)], dtype=np.float32)}
        prev = cosine.previous_window(float(phase), toy)
        windows = executor.sample(obs, num_samples=16, prev_window=prev)
        dirs = cosine.direction(windows, float(cosine.curve(phase)))
        correct.append(np.mean(dirs == cosine.true_direction(float(phase))))
        up = np.mean(dirs == 1)
        minority.append(min(up, 1 - up))
    return {"correct_mode_rate": float(np.mean(correct)), "mode_split": float(np.mean(minority))}
