import json

import pytest
import torch

from policy.checkpoint import load_checkpoint, save_checkpoint
from policy.diff_control import DiffControlPolicy
from policy.errors import CheckpointError
from tests.policy_helpers import tiny_policy


@pytest.fixture
def saved(tmp_path):
    policy = DiffControlPolicy.from_base(tiny_policy(seed=3))
    with torch.no_grad():
        for p in policy.transition.parameters():
            p.add_(0.01)
    path = save_checkpoint(tmp_path / "ckpt", policy, training_steps=42, dataset_fingerprint="abc")
    return policy, path


def test_round_trip_reproduces_samples_and_metadata(saved):
    policy, path = saved
    loaded = load_checkpoint(path, method="diff_control", task="cosine")
    obs = {"state": torch.tensor([[0.2]])}
    prev = torch.rand(1, 8, 1)
    a = policy.eval().sample(obs, 3, prev, generator=torch.Generator().manual_seed(1))
    b = loaded.sample(obs, 3, prev, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    meta = json.loads((path / "config.json").read_text())
    assert meta["method"] == "diff_control" and meta["task"] == "cosine"
    assert meta["window"] == 8 and meta["execution_horizon"] == 4
    assert meta["training_steps"] == 42 and meta["dataset_fingerprint"] == "abc"
    assert meta["normalizer"]["action"]["min"] == [-1.0]


def test_half_precision_weights_are_smaller_and_close(tmp_path, saved):
    policy, path = saved
    half = save_checkpoint(tmp_path / "half", policy, half=True)
    assert (half / "model.safetensors").stat().st_size < 0.6 * (
        path / "model.safetensors"
    ).stat().st_size
    loaded = load_checkpoint(half)
    for (k, v), w in zip(policy.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.allclose(v, w, atol=1e-2, rtol=1e-2), k


def test_missing_directory_says_so(tmp_path):
    with pytest.raises(CheckpointError, match="No checkpoint at"):
        load_checkpoint(tmp_path / "nope")


def test_directory_without_config_is_not_a_checkpoint(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(CheckpointError, match="has no config.json"):
        load_checkpoint(tmp_path / "x")


def test_corrupt_config_is_reported(saved):
    _, path = saved
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(path)


def test_truncated_weights_are_reported(saved):
    _, path = saved
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(path)


def test_missing_weights_are_reported(saved):
    _, path = saved
    (path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="has no model.safetensors"):
        load_checkpoint(path)


def test_another_method_or_task_is_refused_naming_it(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="method 'diff_control', not 'diffusion_policy'"):
        load_checkpoint(path, method="diffusion_policy")
    with pytest.raises(CheckpointError, match="task 'cosine', not 'drum'"):
        load_checkpoint(path, task="drum")


def test_weights_that_do_not_fit_the_config_are_reported(tmp_path, saved):
    _, path = saved
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["method_options"]["unet"]["down_dims"] = [16, 48]
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


def test_a_flipped_bit_in_the_weights_is_caught_by_the_hash(saved):
    _, path = saved
    weights = path / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0x01  # inside the last tensor's data: the file still parses
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="weights do not match config.json's hash"):
        load_checkpoint(path)


def test_another_checkpoints_weights_copied_in_are_caught(tmp_path, saved):
    policy, path = saved
    with torch.no_grad():
        for p in policy.transition.parameters():
            p.add_(0.5)
    other = save_checkpoint(tmp_path / "other", policy)
    (path / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="weights do not match config.json's hash"):
        load_checkpoint(path)


def test_nan_weights_are_named_as_such(tmp_path, saved):
    policy, _ = saved
    with torch.no_grad():
        next(policy.transition.parameters())[0] = float("nan")
    path = save_checkpoint(tmp_path / "nan", policy)
    with pytest.raises(CheckpointError, match="weights contain NaN"):
        load_checkpoint(path)


def test_a_checkpoint_saved_before_hashes_still_loads(saved):
    policy, path = saved
    meta = json.loads((path / "config.json").read_text())
    del meta["weights_sha256"]
    (path / "config.json").write_text(json.dumps(meta))
    loaded = load_checkpoint(path)
    for (k, v), w in zip(policy.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(v, w), k


@pytest.mark.parametrize("field", ["method", "normalizer", "task", "config"])
def test_a_config_missing_a_field_is_reported_in_one_line(saved, field):
    _, path = saved
    meta = json.loads((path / "config.json").read_text())
    del meta[field]
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=f"has no '{field}' field"):
        load_checkpoint(path)
