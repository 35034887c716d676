"""scripts/scale_transition.py: a Diff-Control whose transition model's residuals are S times
the source's (S = 0: its base alone), written as a checkpoint; bad scales and sources refused."""

from __future__ import annotations

import math

import pytest
import torch

from policy.checkpoint import load_checkpoint, read_checkpoint_config, save_checkpoint
from policy.diff_control import DiffControlPolicy
from policy.errors import ConfigError
from tests.policy_helpers import load_script, random_batch, trained_like_base


@pytest.fixture(scope="module")
def script():
    return load_script("scale_transition")


def _trained_diff_control() -> DiffControlPolicy:
    """A tiny Diff-Control whose zero convolutions are no longer zero (as after stage two)."""
    policy = DiffControlPolicy.from_base(trained_like_base())
    torch.manual_seed(4)
    with torch.no_grad():
        for p in policy.transition.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy.eval()


def _noise(policy, batch, prev=True):
    """The noise the policy predicts for one noisy window at denoising step 3."""
    obs = policy.encode_obs({"state": batch["state"]})
    sample = torch.randn(batch["action"].shape, generator=torch.Generator().manual_seed(0))
    prev_norm = policy.action_normalizer.normalize(batch["prev_action"]) if prev else None
    with torch.no_grad():
        return policy.predict_noise(sample, torch.full((len(sample),), 3), obs, prev_norm)


def test_the_residuals_are_scaled_and_zero_leaves_the_base(script):
    source = _trained_diff_control()
    batch = random_batch(source.config)
    base_only, full = _noise(source, batch, prev=False), _noise(source, batch)
    # the test can fail: the previous window does move this transition model's prediction
    assert (full - base_only).abs().max() > 1e-3
    for scale in (0.0, 0.5, 2.0):
        scaled = _trained_diff_control()
        assert script.scale_transition(scaled, scale) > 0
        # the predicted noise is not linear in the scale (the residuals go on through the
        # base's decoder); what is exact is the residuals themselves, and S = 0 (below)
        obs = scaled.encode_obs({"state": batch["state"]})
        cond = scaled.unet.condition(torch.full((4,), 3), obs)
        prev = scaled.action_normalizer.normalize(batch["prev_action"])
        x = torch.randn(batch["action"].shape, generator=torch.Generator().manual_seed(1))
        with torch.no_grad():
            got, want = scaled.control(x, cond, prev), source.control(x, cond, prev)
        for g, w in zip([*got.skips, got.mid], [*want.skips, want.mid], strict=True):
            torch.testing.assert_close(g, scale * w)
    zero = _trained_diff_control()
    script.scale_transition(zero, 0.0)
    torch.testing.assert_close(_noise(zero, batch), base_only)


def test_the_script_writes_a_checkpoint_that_samples_the_scaled_policy(script, tmp_path, capsys):
    source = _trained_diff_control()
    save_checkpoint(tmp_path / "src", source, training_steps=7, dataset_fingerprint="abc")
    assert script.main([str(tmp_path / "src"), str(tmp_path / "out"), "--scale", "1.5"]) == 0
    assert "scaled by 1.5" in capsys.readouterr().out
    meta = read_checkpoint_config(tmp_path / "out")
    assert meta["transition_scaled"]["scale"] == 1.5
    source_meta = read_checkpoint_config(tmp_path / "src")
    assert meta["transition_scaled"]["weights_sha256"] == source_meta["weights_sha256"]
    assert meta["weights_dtype"] == source_meta["weights_dtype"]  # the source's, not rounded
    assert meta["training_steps"] == 7 and meta["dataset_fingerprint"] == "abc"
    written = load_checkpoint(tmp_path / "out").eval()
    expected = _trained_diff_control()
    script.scale_transition(expected, 1.5)
    batch = random_batch(source.config)
    torch.testing.assert_close(_noise(written, batch), _noise(expected, batch))
    assert (_noise(written, batch) - _noise(source, batch)).abs().max() > 1e-4


@pytest.mark.parametrize("scale", [-1.0, math.nan, math.inf])
def test_a_scale_that_is_not_a_finite_non_negative_number_is_refused(script, scale):
    with pytest.raises(ConfigError, match="finite number"):
        script.scale_transition(_trained_diff_control(), scale)


def test_a_source_that_is_not_a_diff_control_is_refused_in_one_line(script, tmp_path, capsys):
    save_checkpoint(tmp_path / "dp", trained_like_base(), training_steps=1, dataset_fingerprint="x")
    assert script.main([str(tmp_path / "dp"), str(tmp_path / "out"), "--scale", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
    assert script.main([str(tmp_path / "missing"), str(tmp_path / "out"), "--scale", "2"]) == 2
    assert "error:" in capsys.readouterr().err
