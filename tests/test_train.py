"""Training: resumes exactly after an interruption; stage two keeps the base; DDP on gloo."""

import json
import os
import subprocess
import sys

import pytest
import torch

from policy.checkpoint import load_checkpoint
from policy.dataset import WindowDataset
from policy.diff_control import DiffControlPolicy
from policy.train import STATE_FILE, TrainConfig, train
from scenes import cosine
from tests.policy_helpers import tiny_policy


def toy_dataset():
    arrays = cosine.episodes(4, seed=0)
    return WindowDataset(
        arrays["action"],
        arrays["episode_ends"],
        8,
        4,
        state=arrays["state"],
        full_windows_only=True,
    )


CFG = dict(steps=20, batch_size=16, lr=1e-3, warmup_steps=2, checkpoint_every=10, log_every=5)


def test_an_interrupted_run_resumes_to_the_same_weights(tmp_path, monkeypatch):
    ds = toy_dataset()
    reference = tiny_policy(seed=0)
    train(reference, ds, TrainConfig(**CFG), tmp_path / "ref", progress=False)

    interrupted = tiny_policy(seed=0)
    original = WindowDataset.iter_batches
    count = {"n": 0}

    def flaky(self, *args, **kwargs):
        for batch in original(self, *args, **kwargs):
            count["n"] += 1
            if count["n"] == 16:  # after the step-10 checkpoint, before step 20
                raise KeyboardInterrupt
            yield batch

    monkeypatch.setattr(WindowDataset, "iter_batches", flaky)
    with pytest.raises(KeyboardInterrupt):
        train(interrupted, ds, TrainConfig(**CFG), tmp_path / "run", progress=False)
    monkeypatch.setattr(WindowDataset, "iter_batches", original)
    assert (tmp_path / "run" / STATE_FILE).exists()
    assert load_checkpoint(tmp_path / "run").checkpoint_meta["training_steps"] == 10

    resumed = tiny_policy(seed=99)  # different init: everything must come from the state file
    summary = train(resumed, ds, TrainConfig(**CFG), tmp_path / "run", progress=False)
    assert summary["step"] == 20
    for (k, a), b in zip(
        reference.state_dict().items(), resumed.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), k
    steps = [
        json.loads(line)["step"]
        for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()
    ]
    assert steps == [5, 10, 15, 20]  # no duplicated lines from the lost steps 11-15


def test_stage_two_training_leaves_the_base_weights_bit_identical(tmp_path):
    ds = toy_dataset()
    base = tiny_policy(seed=0)
    train(base, ds, TrainConfig(**{**CFG, "steps": 10}), tmp_path / "base", progress=False)
    dc = DiffControlPolicy.from_base(base)
    before = {k: v.clone() for k, v in dc.state_dict().items() if not k.startswith("transition.")}
    train(dc, ds, TrainConfig(**{**CFG, "steps": 10}), tmp_path / "dc", progress=False)
    loaded = load_checkpoint(tmp_path / "dc", method="diff_control")
    for k, v in before.items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert not torch.equal(
        loaded.transition.zero_mid.weight, torch.zeros_like(loaded.transition.zero_mid.weight)
    )


def test_resuming_with_another_config_is_refused(tmp_path):
    ds = toy_dataset()
    train(tiny_policy(), ds, TrainConfig(**{**CFG, "steps": 10}), tmp_path / "run", progress=False)
    from policy.errors import CheckpointError

    other = tiny_policy(window=16, horizon=8)
    with pytest.raises(CheckpointError, match="another policy config"):
        train(
            other,
            WindowDataset(ds.action.numpy(), ds.episode_ends, 16, 8, state=ds.state.numpy()),
            TrainConfig(**CFG),
            tmp_path / "run",
            progress=False,
        )


def test_ddp_with_two_gloo_processes_trains_and_writes_one_checkpoint(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "app.cli",
        "train",
        "--task",
        "cosine",
        "--method",
        "diffusion_policy",
        "--out",
        str(tmp_path / "ddp"),
        "--steps",
        "6",
        "--batch-size",
        "16",
        "--episodes",
        "8",
        "--no-progress",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    meta = json.loads((tmp_path / "ddp" / "config.json").read_text())
    assert meta["world_size"] == 2 and meta["training_steps"] == 6
    lines = (tmp_path / "ddp" / "train_log.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["step"] == 6 and len(lines) == len(set(lines))


def test_an_out_directory_that_is_not_this_runs_is_refused_unless_overwrite(tmp_path):
    from policy.errors import ConfigError

    ds = toy_dataset()
    out = tmp_path / "someone_elses"
    out.mkdir()
    (out / "config.json").write_text('{"mine": true}\n')
    (out / "notes.txt").write_text("keep me\n")
    with pytest.raises(ConfigError, match="not a run to resume.*--overwrite"):
        train(tiny_policy(), ds, TrainConfig(**{**CFG, "steps": 2}), out, progress=False)
    assert (out / "config.json").read_text() == '{"mine": true}\n'
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "notes.txt"]

    train(
        tiny_policy(), ds, TrainConfig(**{**CFG, "steps": 2}), out, progress=False, overwrite=True
    )
    assert load_checkpoint(out).checkpoint_meta["training_steps"] == 2
    assert (out / "notes.txt").read_text() == "keep me\n"


def test_an_unfinished_run_before_its_first_checkpoint_is_still_this_runs(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "train_log.jsonl").write_text('{"step": 5, "loss": 1.0}\n')
    (out / "base").mkdir()
    summary = train(
        tiny_policy(), toy_dataset(), TrainConfig(**{**CFG, "steps": 2}), out, progress=False
    )
    assert summary["step"] == 2


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"lr": 0.5}, r"lr 0.001 -> 0.5"),
        ({"batch_size": 4}, r"batch_size 16 -> 4"),
        ({"steps": 40}, r"steps 20 -> 40"),
        ({"seed": 3}, r"seed 0 -> 3"),
    ],
)
def test_resuming_with_other_training_settings_is_refused(tmp_path, change, expected):
    from policy.errors import CheckpointError

    ds = toy_dataset()
    train(tiny_policy(), ds, TrainConfig(**CFG), tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match=f"other training settings \\({expected}\\)"):
        train(tiny_policy(), ds, TrainConfig(**{**CFG, **change}), tmp_path / "run", progress=False)
    # what only changes how often it logs or how the weights are stored still resumes
    train(
        tiny_policy(),
        ds,
        TrainConfig(**{**CFG, "log_every": 7, "half_weights": True}),
        tmp_path / "run",
        progress=False,
    )


def test_resuming_on_another_dataset_is_refused(tmp_path):
    from policy.errors import CheckpointError

    train(tiny_policy(), toy_dataset(), TrainConfig(**CFG), tmp_path / "run", progress=False)
    arrays = cosine.episodes(4, seed=1)
    other = WindowDataset(
        arrays["action"],
        arrays["episode_ends"],
        8,
        4,
        state=arrays["state"],
        full_windows_only=True,
    )
    with pytest.raises(CheckpointError, match="another dataset"):
        train(tiny_policy(), other, TrainConfig(**CFG), tmp_path / "run", progress=False)


def _cli_train(out, *extra):
    from app.cli import main

    return main(
        [
            "train",
            "--task",
            "cosine",
            "--method",
            "diffusion_policy",
            "--out",
            str(out),
            "--steps",
            "3",
            "--batch-size",
            "16",
            "--episodes",
            "8",
            "--no-progress",
            *extra,
        ]
    )


def test_train_seed_makes_two_runs_bit_identical(tmp_path):
    from safetensors.torch import load_file

    torch.manual_seed(12345)  # whatever ran before must not matter
    assert _cli_train(tmp_path / "a") == 0
    torch.rand(7)  # nor what ran in between
    assert _cli_train(tmp_path / "b") == 0
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "model.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert _cli_train(tmp_path / "c", "--seed", "1") == 0
    c = load_file(str(tmp_path / "c" / "model.safetensors"))
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_train_cli_refuses_a_shipped_checkpoint_copy_in_one_line(tmp_path, capsys):
    import shutil

    from policy.checkpoint import read_checkpoint_config

    copy = tmp_path / "copy"
    shutil.copytree("assets/checkpoints/cosine/diffusion_policy", copy)
    steps = read_checkpoint_config(copy)["training_steps"]
    assert _cli_train(copy) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--overwrite" in err, err
    assert read_checkpoint_config(copy)["training_steps"] == steps


def test_a_kept_step_is_the_checkpoint_of_that_step_and_does_not_change_the_run(tmp_path):
    ds = toy_dataset()
    plain = tiny_policy(seed=0)
    train(plain, ds, TrainConfig(**CFG), tmp_path / "plain", progress=False)
    kept = tiny_policy(seed=0)
    train(kept, ds, TrainConfig(**CFG, keep_steps=(7,)), tmp_path / "kept", progress=False)
    early = load_checkpoint(tmp_path / "kept" / "step_7")
    assert early.checkpoint_meta["training_steps"] == 7
    final = load_checkpoint(tmp_path / "kept")
    assert final.checkpoint_meta["training_steps"] == 20
    for (k, a), b in zip(plain.state_dict().items(), kept.state_dict().values(), strict=True):
        assert torch.equal(a, b), k  # keeping a step takes nothing from the run
    assert any(
        not torch.equal(a, b)
        for a, b in zip(early.state_dict().values(), final.state_dict().values(), strict=True)
    )


def test_a_kept_step_outside_the_run_is_refused():
    from policy.errors import ConfigError

    with pytest.raises(ConfigError, match="between 1 and steps=20"):
        TrainConfig(**CFG, keep_steps=(21,))


def test_diff_controls_stage_two_takes_its_presets_own_step_count(tmp_path, monkeypatch):
    import dataclasses

    import policy.train
    from app import cli, presets

    key = ("cosine", "diff_control")
    row = dataclasses.replace(
        presets.PRESETS[key], steps=5, lr=1e-3, transition_steps=7, transition_lr=2e-3
    )
    monkeypatch.setitem(presets.PRESETS, key, row)
    seen = []

    def fake_train(policy, dataset, config, out_dir, *args, **kwargs):
        seen.append((out_dir.name, config.steps, config.lr))
        return {"step": config.steps, "loss": 0.0, "seconds": 0.0}

    monkeypatch.setattr(policy.train, "train", fake_train)
    argv = ["train", "--task", "cosine", "--method", "diff_control", "--episodes", "4",
            "--out", str(tmp_path / "dc"), "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    assert seen == [("base", 5, 1e-3), ("dc", 7, 2e-3)]
    seen.clear()
    # --steps and --lr set both stages
    assert cli.main([*argv, "--steps", "3", "--lr", "5e-4"]) == 0
    assert seen == [("base", 3, 5e-4), ("dc", 3, 5e-4)]


def test_train_window_sets_the_checkpoints_window_and_a_mismatched_base_is_refused(
    tmp_path, capsys
):
    from app import cli

    data = str(tmp_path / "drum.zarr")
    collect = ["collect", "--task", "drum", "--episodes", "2", "--image-size", "32"]
    assert cli.main([*collect, "--no-progress", "--out", data]) == 0
    base = tmp_path / "dp24"
    train = ["train", "--task", "drum", "--data", data, "--steps", "2", "--no-progress"]
    assert (
        cli.main([*train, "--method", "diffusion_policy", "--window", "24", "--out", str(base)])
        == 0
    )
    policy = load_checkpoint(base)
    assert policy.config.window == 24
    obs = {
        "state": torch.zeros(1, policy.config.state_dim),
        "image": torch.zeros(1, 3, 32, 32),
        "lang": torch.zeros(1, policy.config.lang_dim),
    }
    assert policy.sample(obs, 1).shape[2] == 24
    capsys.readouterr()
    # a transition model on that base needs the base's window
    code = cli.main(
        [*train, "--method", "diff_control", "--base", str(base), "--out", str(tmp_path / "dc")]
    )
    assert code == 2
    assert "--window 24" in capsys.readouterr().err
    assert (
        cli.main(
            [*train, "--method", "diffusion_policy", "--window", "10", "--out", str(tmp_path / "x")]
        )
        == 2
    )


def test_train_execution_horizon_is_recorded_and_diff_control_takes_the_bases(
    tmp_path, capsys, monkeypatch
):
    """--execution-horizon sets h in the checkpoint (what evaluation executes per window) and
    the offset the transition model's previous windows are cut with (and moved by, with
    --align-previous); a Diff-Control stage two on a --base takes the base's h unless told
    otherwise."""
    import policy.train
    from app import cli

    train = _tiny_drum(tmp_path)
    base = tmp_path / "dp24h12"
    argv = [*train, "--method", "diffusion_policy", "--window", "24", "--execution-horizon", "12"]
    assert cli.main([*argv, "--out", str(base)]) == 0
    assert load_checkpoint(base).config.execution_horizon == 12
    offsets = []
    real_train = policy.train.train

    def recording_train(pol, dataset, *args, **kwargs):
        offsets.append(dataset.execution_horizon)
        return real_train(pol, dataset, *args, **kwargs)

    monkeypatch.setattr(policy.train, "train", recording_train)
    dc = ["--method", "diff_control", "--base", str(base), "--window", "24"]
    assert cli.main([*train, *dc, "--out", str(tmp_path / "dc")]) == 0
    assert load_checkpoint(tmp_path / "dc").config.execution_horizon == 12 and offsets == [12]
    assert cli.main([*train, *dc, "--execution-horizon", "6", "--out", str(tmp_path / "dc6")]) == 0
    assert load_checkpoint(tmp_path / "dc6").config.execution_horizon == 6 and offsets[-1] == 6
    # an aligned previous window is moved by this run's h, not the base's
    aligned = [*train, *dc, "--execution-horizon", "6", "--align-previous"]
    assert cli.main([*aligned, "--out", str(tmp_path / "dc6a")]) == 0
    dc6a = load_checkpoint(tmp_path / "dc6a")
    assert dc6a.options.align_previous and dc6a.transition.prev_encoder[0].shift == 6
    capsys.readouterr()
    assert cli.main([*argv, "--align-previous", "--out", str(tmp_path / "dpa")]) == 2
    assert "--align-previous only applies to --method diff_control" in capsys.readouterr().err
    for bad in ("0", "25"):
        code = cli.main([*argv[:-1], bad, "--out", str(tmp_path / f"bad{bad}")])
        assert code == 2 and "between 1 and the window (24)" in capsys.readouterr().err
    cosine = ["train", "--task", "cosine", "--method", "diffusion_policy", "--no-progress"]
    assert cli.main([*cosine, "--execution-horizon", "4", "--out", str(tmp_path / "c")]) == 2
    assert "robot tasks" in capsys.readouterr().err


def test_train_data_episodes_trains_on_those_episodes_only_and_says_so(
    tmp_path, capsys, monkeypatch
):
    """--data-episodes A-B: the windows come from episodes A..B of --data (e.g. Diff-Control's
    transition model on demonstrations its base never saw), config.json records the range,
    and a range the dataset does not hold is one line, not a traceback."""
    import numpy as np

    import policy.train
    from app import cli
    from policy.checkpoint import read_checkpoint_config
    from policy.dataset import load_replay_buffer

    data = str(tmp_path / "drum.zarr")
    collect = ["collect", "--task", "drum", "--episodes", "3", "--image-size", "32"]
    assert cli.main([*collect, "--no-progress", "--out", data]) == 0
    buf = load_replay_buffer(data)
    ends = buf["episode_ends"]
    seen = []
    real_train = policy.train.train

    def recording_train(pol, dataset, *args, **kwargs):
        seen.append(dataset.action.numpy().copy())
        return real_train(pol, dataset, *args, **kwargs)

    monkeypatch.setattr(policy.train, "train", recording_train)
    train = ["train", "--task", "drum", "--data", data, "--steps", "2", "--no-progress"]
    dp = [*train, "--method", "diffusion_policy"]
    assert cli.main([*dp, "--data-episodes", "1-2", "--out", str(tmp_path / "dp")]) == 0
    assert np.array_equal(seen[-1], buf["action"][ends[0] :])
    assert read_checkpoint_config(tmp_path / "dp")["data_episodes"] == [1, 2]
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    capsys.readouterr()
    assert cli.main([*dc, "--data-episodes", "0-0", "--out", str(tmp_path / "dc")]) == 0
    assert "image features" not in capsys.readouterr().err  # --no-progress hides every bar
    assert np.array_equal(seen[-1], buf["action"][: ends[0]])
    assert read_checkpoint_config(tmp_path / "dc")["data_episodes"] == [0, 0]
    capsys.readouterr()
    assert cli.main([*dp, "--data-episodes", "1-3", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has 3 episodes" in err, err
    for bad in ("2-1", "7", "a-b"):
        with pytest.raises(SystemExit):
            cli.main([*dp, "--data-episodes", bad, "--out", str(tmp_path / "y")])
        assert "episode" in capsys.readouterr().err
    cosine = ["train", "--task", "cosine", "--method", "diffusion_policy", "--no-progress"]
    assert cli.main([*cosine, "--data-episodes", "0-1", "--out", str(tmp_path / "c")]) == 2
    assert "robot tasks" in capsys.readouterr().err


def _tiny_drum(tmp_path) -> list[str]:
    """Two drum episodes at 32 px in tmp_path; the `train` arguments for two steps on them."""
    from app import cli

    data = str(tmp_path / "drum.zarr")
    collect = ["collect", "--task", "drum", "--episodes", "2", "--image-size", "32"]
    assert cli.main([*collect, "--no-progress", "--out", data]) == 0
    return ["train", "--task", "drum", "--data", data, "--steps", "2", "--no-progress"]


def _each_refused_in_one_line(bad, tmp_path, capsys) -> None:
    """Every (argv, message) of `bad` exits 2 with that message as its one line of stderr."""
    from app import cli

    for i, (argv, message) in enumerate(bad):
        assert cli.main([*argv, "--out", str(tmp_path / f"bad{i}")]) == 2, message
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err


def test_train_own_prev_from_gives_the_sampled_previous_windows_and_records_them(
    tmp_path, capsys, monkeypatch
):
    """--own-prev-from DIR: before stage two trains, that Diff-Control checkpoint samples each
    training window's previous window (its window h steps earlier); --own-prev-prob of the
    batches' rows get those, config.json says from where and how many, and every bad
    combination is one line."""
    import policy.train
    from app import cli
    from policy.checkpoint import read_checkpoint_config

    train = _tiny_drum(tmp_path)
    assert cli.main([*train, "--method", "diffusion_policy", "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--out", str(tmp_path / "dc")]) == 0
    seen = []
    real_train = policy.train.train

    def recording_train(pol, dataset, *args, **kwargs):
        seen.append((dataset.own_prev, dataset.own_prev_prob, dataset))
        return real_train(pol, dataset, *args, **kwargs)

    monkeypatch.setattr(policy.train, "train", recording_train)
    own = ["--own-prev-from", str(tmp_path / "dc")]
    assert cli.main([*dc, *own, "--own-prev-prob", "1", "--out", str(tmp_path / "own")]) == 0
    windows, prob, dataset = seen[-1]
    assert prob == 1.0 and windows.shape == (len(dataset), 16, 7)
    rows = torch.arange(len(dataset))
    assert torch.equal(dataset.batch(rows)["prev_action"], windows)
    _, inside = dataset.previous_step(rows)
    recorded = dataset.batch_at(dataset.indices)["prev_action"]
    assert not torch.allclose(windows[inside], recorded[inside], atol=1e-3)
    recorded_meta = read_checkpoint_config(tmp_path / "own")["own_previous"]
    assert recorded_meta["from"] == str(tmp_path / "dc") and recorded_meta["prob"] == 1.0
    assert cli.main([*dc, *own, "--out", str(tmp_path / "half")]) == 0
    assert seen[-1][1] == 0.5  # the default share
    assert "own_previous" not in read_checkpoint_config(tmp_path / "dc")
    capsys.readouterr()
    bad = [
        ([*dc, "--own-prev-prob", "0.5"], "needs --own-prev-from"),
        ([*dc, *own, "--own-prev-prob", "0"], "should be in (0, 1]"),
        ([*train, "--method", "image_bc", *own], "only apply to --method diff_control"),
        ([*dc, *own, "--execution-horizon", "4"], "this run's windows are W=16, h=4"),
        ([*dc, "--own-prev-from", str(tmp_path / "nothing")], "nothing"),
    ]
    _each_refused_in_one_line(bad, tmp_path, capsys)


def test_train_resample_phrasings_overrides_the_preset_and_is_recorded(
    tmp_path, monkeypatch, capsys
):
    import dataclasses

    from app import cli, presets

    data = str(tmp_path / "drum.zarr")
    collect = ["collect", "--task", "drum", "--counts", "2,4", "--episodes", "2"]
    assert cli.main([*collect, "--image-size", "32", "--no-progress", "--out", data]) == 0
    train = ["train", "--task", "drum", "--method", "diffusion_policy", "--data", data,
             "--steps", "2", "--no-progress"]  # fmt: skip

    def drawn_from(out):
        meta = json.loads((out / "config.json").read_text())
        return json.dumps(meta).count('"resampled_phrasings"'), meta

    assert cli.main([*train, "--out", str(tmp_path / "off")]) == 0
    assert drawn_from(tmp_path / "off")[0] == 0  # the preset's: off
    assert cli.main([*train, "--resample-phrasings", "--out", str(tmp_path / "on")]) == 0
    count, meta = drawn_from(tmp_path / "on")
    # two counts' phrasings, the recorded ones and the extra ones of each
    from scenes.drum_instructions import paraphrases

    assert count == 1
    bank = 2 * len(paraphrases("hit the drum twice"))
    assert f'"resampled_phrasings": {bank}' in json.dumps(meta)
    key = ("drum", "diffusion_policy")
    monkeypatch.setitem(
        presets.PRESETS, key, dataclasses.replace(presets.PRESETS[key], resample_phrasings=True)
    )
    assert cli.main([*train, "--no-resample-phrasings", "--out", str(tmp_path / "no")]) == 0
    assert drawn_from(tmp_path / "no")[0] == 0
    capsys.readouterr()
    code = cli.main(["train", "--task", "cosine", "--method", "diffusion_policy",
                     "--resample-phrasings", "--out", str(tmp_path / "c")])  # fmt: skip
    assert code == 2
    assert "drum task only" in capsys.readouterr().err


def _record_starting_weights(monkeypatch) -> list[dict]:
    """Patch `policy.train.train` to keep each run's weights as training begins."""
    import policy.train

    started = []
    real_train = policy.train.train

    def recording_train(pol, *args, **kwargs):
        started.append({k: v.clone() for k, v in pol.state_dict().items()})
        return real_train(pol, *args, **kwargs)

    monkeypatch.setattr(policy.train, "train", recording_train)
    return started


def test_train_init_from_starts_stage_two_from_a_trained_transition_model(
    tmp_path, capsys, monkeypatch
):
    """--init-from DIR: stage two begins at that Diff-Control's weights (a fine-tune), records
    it, and refuses a checkpoint that is not a Diff-Control on this --base in one line."""
    from app import cli
    from policy.checkpoint import load_checkpoint, read_checkpoint_config

    train = _tiny_drum(tmp_path)
    dp = [*train, "--method", "diffusion_policy"]
    assert cli.main([*dp, "--out", str(tmp_path / "dp")]) == 0
    assert cli.main([*dp, "--seed", "1", "--out", str(tmp_path / "dp1")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--lr", "0.05", "--out", str(tmp_path / "dc")]) == 0
    trained = load_checkpoint(tmp_path / "dc").state_dict()
    started = _record_starting_weights(monkeypatch)
    init = ["--init-from", str(tmp_path / "dc")]
    assert cli.main([*dc, *init, "--out", str(tmp_path / "ft")]) == 0
    moved = [k for k in trained if k.startswith("transition.")]
    assert moved and all(torch.equal(started[-1][k], trained[k]) for k in trained)
    assert cli.main([*dc, "--out", str(tmp_path / "plain")]) == 0  # without: the base's copy
    assert not all(torch.equal(started[-1][k], trained[k]) for k in moved)
    assert read_checkpoint_config(tmp_path / "ft")["init_from"] == {
        "checkpoint": str(tmp_path / "dc"), "training_steps": 2
    }  # fmt: skip
    assert "init_from" not in read_checkpoint_config(tmp_path / "plain")
    capsys.readouterr()
    other_base = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp1")]
    bad = [
        ([*train, "--method", "diff_control", *init], "needs --base"),
        ([*dp, *init], "not 'diffusion_policy'"),
        ([*other_base, *init], "trained on another base"),
        ([*dc, "--init-from", str(tmp_path / "dp")], "not 'diff_control'"),
        ([*dc, "--init-from", str(tmp_path / "nothing")], "No checkpoint"),
    ]
    _each_refused_in_one_line(bad, tmp_path, capsys)


def test_train_init_from_carries_weights_to_a_longer_window(tmp_path, capsys, monkeypatch):
    """--init-from on a Diffusion Policy (a fine-tune, here to W = 24 from W = 16: the temporal
    U-Net's weights do not depend on W), and --init-transition-only: a Diff-Control's
    transition model put on another base, whose frozen weights stay that base's."""
    from app import cli
    from policy.checkpoint import load_checkpoint, read_checkpoint_config

    train = _tiny_drum(tmp_path)
    dp = [*train, "--method", "diffusion_policy"]
    assert cli.main([*dp, "--lr", "0.05", "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--lr", "0.05", "--out", str(tmp_path / "dc")]) == 0
    source_dp = load_checkpoint(tmp_path / "dp").state_dict()
    source_dc = load_checkpoint(tmp_path / "dc").state_dict()
    started = _record_starting_weights(monkeypatch)
    long_dp = [*dp, "--window", "24", "--init-from", str(tmp_path / "dp")]
    assert cli.main([*long_dp, "--out", str(tmp_path / "dp24")]) == 0
    assert all(torch.equal(started[-1][k], v) for k, v in source_dp.items()), "not carried"
    assert load_checkpoint(tmp_path / "dp24").config.window == 24
    assert read_checkpoint_config(tmp_path / "dp24")["init_from"] == {
        "checkpoint": str(tmp_path / "dp"), "training_steps": 2, "window": 16
    }  # fmt: skip
    base24 = load_checkpoint(tmp_path / "dp24").state_dict()
    dc24 = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp24"), "--window",
            "24", "--init-from", str(tmp_path / "dc")]  # fmt: skip
    assert cli.main([*dc24, "--init-transition-only", "--out", str(tmp_path / "dc24")]) == 0
    start = started[-1]
    moved = [k for k in source_dc if k.startswith("transition.")]
    assert moved and all(torch.equal(start[k], source_dc[k]) for k in moved)
    assert all(torch.equal(start[f"base.{k}"], v) for k, v in base24.items()
               if f"base.{k}" in start)  # fmt: skip
    frozen_keys = [k for k in start if not k.startswith("transition.")]
    assert any(not torch.equal(start[k], source_dc[k]) for k in frozen_keys)  # --base's
    assert read_checkpoint_config(tmp_path / "dc24")["init_from"]["transition_only"] is True
    # A fine-tune of a fine-tune records the chain: dc24's start (W = 16) under its own.
    again = [*dc24[:-2], "--init-from", str(tmp_path / "dc24"), "--init-transition-only"]
    assert cli.main([*again, "--out", str(tmp_path / "dc24b")]) == 0
    chain = read_checkpoint_config(tmp_path / "dc24b")["init_from"]
    assert chain["checkpoint"] == str(tmp_path / "dc24") and "window" not in chain
    assert chain["init_from"] == read_checkpoint_config(tmp_path / "dc24")["init_from"]
    assert chain["init_from"]["window"] == 16
    capsys.readouterr()
    bad = [
        ([*dc24], "--init-transition-only takes its transition model alone"),
        ([*dc, "--init-transition-only"], "goes with --method diff_control --init-from"),
        ([*train, "--method", "image_bc", "--init-from", str(tmp_path / "dp")],
         "diffusion_policy or diff_control"),
        ([*dp, "--init-from", str(tmp_path / "dc")], "not 'diffusion_policy'"),
    ]  # fmt: skip
    _each_refused_in_one_line(bad, tmp_path, capsys)


def test_train_lang_noise_reaches_the_transition_models_options(tmp_path, capsys):
    from app import cli
    from policy.checkpoint import load_checkpoint

    train = _tiny_drum(tmp_path)
    assert cli.main([*train, "--method", "diffusion_policy", "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--lang-noise", "0.03", "--out", str(tmp_path / "dc")]) == 0
    assert load_checkpoint(tmp_path / "dc").options.lang_noise == 0.03
    assert cli.main([*dc, "--out", str(tmp_path / "plain")]) == 0
    assert load_checkpoint(tmp_path / "plain").options.lang_noise == 0.0  # the preset's
    capsys.readouterr()
    bad = [
        ([*train, "--method", "image_bc", "--lang-noise", "0.03"], "only applies"),
        ([*dc, "--lang-noise", "1.5"], "should be in [0, 1)"),
    ]
    _each_refused_in_one_line(bad, tmp_path, capsys)


def test_train_own_language_fine_tunes_a_transition_model_without_one(
    tmp_path, capsys, monkeypatch
):
    """--own-language with --init-from a Diff-Control that reads the base's projection: the
    new projection starts as the base's, the rest as that checkpoint's, and it is saved."""
    from app import cli
    from policy.checkpoint import load_checkpoint

    train = _tiny_drum(tmp_path)
    assert cli.main([*train, "--method", "diffusion_policy", "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--lr", "0.05", "--out", str(tmp_path / "dc")]) == 0
    started = _record_starting_weights(monkeypatch)
    own = [*dc, "--own-language", "--init-from", str(tmp_path / "dc")]
    assert cli.main([*own, "--out", str(tmp_path / "own")]) == 0
    source, tuned = load_checkpoint(tmp_path / "dc"), load_checkpoint(tmp_path / "own")
    assert tuned.options.own_language and not source.options.own_language
    start = started[-1]
    torch.testing.assert_close(start["transition.lang.weight"], source.obs_encoder.lang.weight)
    for name, value in source.state_dict().items():
        torch.testing.assert_close(start[name], value, msg=name)
    assert not torch.equal(tuned.transition.lang.weight, start["transition.lang.weight"])
    capsys.readouterr()
    argv = [*train, "--method", "image_bc", "--own-language", "--out", str(tmp_path / "bad")]
    assert cli.main(argv) == 2
    assert "only applies to --method diff_control" in capsys.readouterr().err


def test_train_paraphrase_weight_pairs_phrasings_of_one_count(tmp_path, capsys, monkeypatch):
    """--paraphrase-weight: stage two's batches hold a second phrasing of each row's count
    (`lang_alt`), the loss reads it, the option is saved; without --resample-phrasings or
    --own-language it is one line."""
    from app import cli
    from policy.checkpoint import load_checkpoint
    from policy.diff_control import DiffControlPolicy

    data = str(tmp_path / "drum.zarr")
    collect = ["collect", "--task", "drum", "--counts", "2,4", "--episodes", "2"]
    assert cli.main([*collect, "--image-size", "32", "--no-progress", "--out", data]) == 0
    train = ["train", "--task", "drum", "--data", data, "--steps", "2", "--no-progress"]
    assert cli.main([*train, "--method", "diffusion_policy", "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    seen = []
    real = DiffControlPolicy.paraphrase_spread

    def recording(self, batch):
        seen.append((batch["lang"].clone(), batch["lang_alt"].clone()))
        return real(self, batch)

    monkeypatch.setattr(DiffControlPolicy, "paraphrase_spread", recording)
    pair = ["--own-language", "--paraphrase-weight", "0.5", "--resample-phrasings"]
    assert cli.main([*dc, *pair, "--out", str(tmp_path / "dc")]) == 0
    assert load_checkpoint(tmp_path / "dc").options.paraphrase_weight == 0.5
    assert len(seen) == 2  # one per step
    lang, alt = seen[0]
    assert lang.shape == alt.shape and not torch.equal(lang, alt)
    capsys.readouterr()
    bad = [
        ([*dc, "--own-language", "--paraphrase-weight", "0.5"], "add --resample-phrasings"),
        ([*dc, "--paraphrase-weight", "0.5", "--resample-phrasings"], "own_language"),
        ([*dc, *pair[:2], "-1", "--resample-phrasings"], "should be 0 or more"),
    ]
    _each_refused_in_one_line(bad, tmp_path, capsys)


def test_train_target_weight_gives_the_base_a_target_head_and_stage_two_builds_on_it(
    tmp_path, capsys
):
    """--target-weight W: the Diffusion Policy trains a target head (a fine-tune of one
    without starts it fresh), config.json records W, and a transition model without such a
    head goes onto that base with --init-transition-only. Bad uses are refused in one line."""
    from app import cli
    from policy.checkpoint import load_checkpoint, read_checkpoint_config

    train = _tiny_drum(tmp_path)
    dp = [*train, "--method", "diffusion_policy"]
    assert cli.main([*dp, "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--out", str(tmp_path / "dc")]) == 0
    aux = [*dp, "--target-weight", "0.5", "--init-from", str(tmp_path / "dp")]
    assert cli.main([*aux, "--out", str(tmp_path / "aux")]) == 0
    base = load_checkpoint(tmp_path / "aux")
    assert base.options.target_weight == 0.5 and base.target_head is not None
    assert read_checkpoint_config(tmp_path / "aux")["init_from"]["fresh_target_head"] is True
    assert load_checkpoint(tmp_path / "dp").target_head is None
    on_aux = [*train, "--method", "diff_control", "--base", str(tmp_path / "aux")]
    ft = [*on_aux, "--init-from", str(tmp_path / "dc"), "--init-transition-only"]
    assert cli.main([*ft, "--out", str(tmp_path / "dc_aux")]) == 0
    policy = load_checkpoint(tmp_path / "dc_aux")
    assert torch.equal(policy.target_head.weight, base.target_head.weight)
    capsys.readouterr()
    bad = [
        ([*train, "--method", "image_bc", "--target-weight", "1"],
         "diffusion_policy or diff_control"),
        ([*dc, "--target-weight", "1"], "with --base the base is already trained"),
        ([*dp, "--target-weight", "-1"], "should be a number >= 0"),
        ([*dp, "--target-weight", "nan"], "should be a number >= 0"),
        (["train", "--task", "cosine", "--method", "diffusion_policy", "--steps", "1",
          "--no-progress", "--target-weight", "1"], "needs a camera"),
    ]  # fmt: skip
    _each_refused_in_one_line(bad, tmp_path, capsys)
