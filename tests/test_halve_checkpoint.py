"""scripts/halve_checkpoint.py: a checkpoint written again with float16 weights."""

from __future__ import annotations

import json

import torch

from tests.policy_helpers import load_script, tiny_policy


def test_halving_rounds_the_weights_and_keeps_how_it_was_trained(tmp_path, capsys):
    from policy.checkpoint import load_checkpoint, read_checkpoint_config, save_checkpoint

    m = load_script("halve_checkpoint")
    policy = tiny_policy()
    extra = {"init_from": {"checkpoint": "elsewhere", "window": 16}, "train_config": {"steps": 9}}
    save_checkpoint(tmp_path / "src", policy, training_steps=9, dataset_fingerprint="f" * 16,
                    extra=extra)  # fmt: skip
    (tmp_path / "src" / "train_log.jsonl").write_text('{"step": 9, "loss": 0.5}\n')
    assert m.main([str(tmp_path / "src"), str(tmp_path / "half")]) == 0
    meta, source = (
        read_checkpoint_config(tmp_path / "half"),
        read_checkpoint_config(tmp_path / "src"),
    )
    assert meta["weights_dtype"] == "float16" and source["weights_dtype"] == "float32"
    assert (meta["training_steps"], meta["dataset_fingerprint"]) == (9, "f" * 16)
    assert meta["init_from"] == extra["init_from"] and meta["train_config"]["half_weights"]
    assert meta["halved_from"]["weights_sha256"] == source["weights_sha256"]
    assert (tmp_path / "half" / "train_log.jsonl").read_text() == '{"step": 9, "loss": 0.5}\n'
    halved = load_checkpoint(tmp_path / "half").state_dict()
    for key, value in load_checkpoint(tmp_path / "src").state_dict().items():
        want = value.half().float() if value.is_floating_point() else value
        assert torch.equal(halved[key], want), key
    size = (tmp_path / "half" / "model.safetensors").stat().st_size
    assert size < 0.6 * (tmp_path / "src" / "model.safetensors").stat().st_size
    capsys.readouterr()
    assert m.main([str(tmp_path / "nothing"), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1, err
    assert json.loads((tmp_path / "src" / "config.json").read_text()) == source  # untouched
