"""The training step `train` takes, and scripts/bench_train_step.py, which times it."""

import json

import pytest
import torch

from app.presets import preset
from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from policy.train import TrainConfig, optimisers, training_step
from tests.policy_helpers import load_script, random_batch, tiny_policy, trained_like_base


def _setup(policy, steps=10):
    config = TrainConfig(steps=steps, batch_size=4, lr=1e-2, warmup_steps=0)
    params = list(policy.trainable_parameters())
    return config, params, *optimisers(params, config)


def test_a_training_step_moves_the_trainable_weights_and_their_ema_only():
    policy = DiffControlPolicy.from_base(trained_like_base())
    policy.train()
    config, params, optimizer, schedule, ema = _setup(policy)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    loss = training_step(
        policy, random_batch(policy.config), params, optimizer, schedule, ema, 1.0, 0
    )
    assert torch.isfinite(loss)
    after = policy.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved and all(k.startswith("transition.") for k in moved)
    assert schedule.last_epoch == 1 and ema.optimization_step == 1


def test_a_non_finite_loss_is_refused_before_any_weight_changes():
    policy = tiny_policy()
    policy.train()
    config, params, optimizer, schedule, ema = _setup(policy)
    diverged = lambda batch: policy(batch) * float("nan")  # noqa: E731  (a diverged run)
    before = [p.detach().clone() for p in params]
    with pytest.raises(ConfigError, match="became nan at step 7; lower --lr"):
        training_step(
            diverged, random_batch(policy.config), params, optimizer, schedule, ema, 1.0, 7
        )
    assert all(torch.equal(a, b) for a, b in zip(before, params, strict=True))
    assert schedule.last_epoch == 0


def test_the_bench_times_diff_controls_stage_two_as_train_runs_it(capsys):
    bench = load_script("bench_train_step")
    code = bench.main(
        "--task drum --methods diffusion_policy diff_control --steps 1 --batch-size 2 --json".split()
    )
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    rows = {r["method"]: r for r in result["rows"]}
    dp, dc = rows["diffusion_policy"], rows["diff_control"]
    # Stage two trains the transition model only, for the preset's own step count, on the
    # base's cached image features: no image encoder in its step.
    assert dc["trainable_params"] < dp["trainable_params"]
    assert dc["preset_steps"] == preset("drum", "diff_control").transition_steps
    assert dp["preset_steps"] == preset("drum", "diffusion_policy").steps
    assert "cached" in dc["stage"] and dc["gflop_per_step"] < dp["gflop_per_step"] / 2
    assert result["sgemm_gflops"] > 0
    for r in (dp, dc):
        assert r["batch_size"] == 2 and r["ms_per_step"] > 0
        assert r["preset_minutes"] == pytest.approx(
            r["preset_steps"] * r["ms_per_step"] / 60000, abs=0.051
        )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "pond"], "unknown task 'pond'"),
        (["--methods", "bid"], "unknown or untrained method"),
        (["--steps", "0"], "should be positive"),
    ],
)
def test_the_bench_refuses_bad_arguments_in_one_line(argv, message, capsys):
    bench = load_script("bench_train_step")
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
