"""A Diff-Control whose transition model acts only where its camera is blocked
(`transition_when="blocked"`, docs/baselines.md): its base where the frame sees, the paper's
Diff-Control where the frame is the blocked view, on the eager and the fast paths, through a
checkpoint, `scripts/gate_transition.py` and `diffcontrol train --transition-when`."""

from __future__ import annotations

import pytest
import torch

import policy.fast as fast
from app.checkpoints import checkpoint_dir
from policy.checkpoint import load_checkpoint, read_checkpoint_config, save_checkpoint
from policy.config import PolicyConfig
from policy.errors import ConfigError
from policy.registry import build_policy
from tests.policy_helpers import load_script

BACKENDS = ["torch", "onnxruntime"] if fast.onnxruntime_available() else ["torch"]
BOARD = 0.3  # the synthetic blocked view: a grey frame


@pytest.fixture(scope="module")
def paper():
    """The shipped duck Diff-Control, made to condition on every previous window (the paper)."""
    return load_checkpoint(checkpoint_dir("duck", "diff_control")).ungated()


@pytest.fixture(scope="module")
def gated(paper):
    policy = paper.with_transition_when("blocked")
    policy.set_blocked_view(torch.full((4, 3, 96, 96), BOARD) + 0.01 * torch.randn(4, 3, 96, 96))
    return policy


def _obs(blocked: bool, seed: int = 0, batch: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, 96, 96, generator=g)  # a frame far from the grey board
    if blocked:
        image = BOARD + 0.02 * (image - 0.5)
    return {
        "state": 0.4 + 0.2 * torch.rand(batch, 7, generator=g),
        "image": image,
        "lang": 0.1 * torch.randn(batch, 384, generator=g),
    }


def _seeded(sampler, obs, prev):
    return sampler.sample(obs, 2, prev, generator=torch.Generator().manual_seed(3))


@pytest.mark.parametrize("backend", BACKENDS)
def test_gated_diff_control_is_its_base_where_it_sees_and_the_paper_where_blocked(
    paper, gated, backend, tmp_path
):
    prev = _seeded(paper, _obs(False, seed=5), None)[:, 0]
    samplers = {"eager": (paper, gated)}
    if backend != "torch":
        samplers[backend] = tuple(fast.make_fast(p, cache_dir=tmp_path) for p in (paper, gated))
    for name, (paper_s, gated_s) in samplers.items():
        clear, blocked = _obs(False), _obs(True)
        base_only = _seeded(paper_s, clear, None)
        # the test can fail: on this frame the previous window does change the paper's window
        assert (base_only - _seeded(paper_s, clear, prev)).abs().max() > 1e-3, name
        torch.testing.assert_close(_seeded(gated_s, clear, prev), base_only, atol=1e-5, rtol=0)
        torch.testing.assert_close(
            _seeded(gated_s, blocked, prev), _seeded(paper_s, blocked, prev), atol=1e-5, rtol=0
        )


def test_the_blocked_view_is_what_the_frames_are_compared_with(gated):
    assert gated.sees(_obs(False, batch=3)["image"]).all()
    assert not gated.sees(_obs(True, batch=3)["image"]).any()
    mixed = {k: torch.cat([_obs(False)[k], _obs(True)[k]]) for k in ("state", "image", "lang")}
    with pytest.raises(ConfigError, match="all blocked or all clear"):
        gated.sample(mixed, 1, torch.zeros(2, gated.config.window, gated.config.action_dim))


def test_a_gate_without_a_blocked_view_or_a_camera_is_refused(paper):
    empty = paper.with_transition_when("blocked")
    prev = torch.zeros(1, paper.config.window, paper.config.action_dim)
    with pytest.raises(ConfigError, match="holds no blocked view"):
        empty.sample(_obs(False), 1, prev)
    with pytest.raises(ConfigError, match="shape"):
        empty.set_blocked_view(torch.zeros(2, 3, 32, 32))
    with pytest.raises(ConfigError, match="at least one finite"):
        empty.set_blocked_view(torch.full((1, 3, 96, 96), float("nan")))
    with pytest.raises(ConfigError, match="transition_when"):
        paper.with_transition_when("sometimes")
    data = paper.config.to_dict()
    data["image_size"] = None
    data["method_options"] = {**data["method_options"], "transition_when": "blocked"}
    with pytest.raises(ConfigError, match="needs a camera"):
        build_policy(PolicyConfig.from_dict(data))


def test_a_gated_checkpoint_keeps_its_blocked_view(gated, tmp_path):
    save_checkpoint(tmp_path / "gated", gated, half=True)
    loaded = load_checkpoint(tmp_path / "gated")
    assert loaded.options.transition_when == "blocked"
    torch.testing.assert_close(loaded.blocked_view, gated.blocked_view, atol=1e-3, rtol=0)
    prev = torch.zeros(1, gated.config.window, gated.config.action_dim)
    assert loaded.previous_for(_obs(False), prev) is None
    assert loaded.previous_for(_obs(True), prev) is prev


def _duck_data(tmp_path, name: str, fraction: float) -> str:
    from scenes.dataset import collect

    out = tmp_path / name
    collect("duck", 1, out, seed=3, image_size=96, progress=False, occlusion_fraction=fraction)
    return str(out)


def test_the_gate_script_writes_the_shipped_weights_with_the_datas_blocked_view(tmp_path, capsys):
    script = load_script("gate_transition")
    source = checkpoint_dir("duck", "diff_control")
    data = _duck_data(tmp_path, "blocked.zarr", 1.0)
    out = tmp_path / "gated"
    capsys.readouterr()
    assert script.main([str(source), str(out), "--data", data]) == 0
    said = capsys.readouterr().out
    farthest, nearest = script.separation(load_checkpoint(out), data)
    assert farthest < 0.1 <= nearest  # the data's own frames fall on the right side
    assert f"blocked frames within {farthest:.3f}" in said and f"{nearest:.3f} or more" in said
    meta = read_checkpoint_config(out)
    assert meta["config"]["method_options"]["transition_when"] == "blocked"
    assert meta["blocked_view"]["from"] == data and meta["blocked_view"]["frames"] >= 1
    source_meta = read_checkpoint_config(source)
    assert meta["gated_from"]["weights_sha256"] == source_meta["weights_sha256"]
    assert meta["weights_dtype"] == source_meta["weights_dtype"]
    policy, shipped = load_checkpoint(out), load_checkpoint(source)
    weights = shipped.state_dict()
    for key, value in policy.state_dict().items():
        if key != "blocked_view":
            assert torch.equal(value, weights[key]), key
    frames = script.recorded_blocked_frames(data)
    assert not policy.sees(frames).any()
    clear = _duck_data(tmp_path, "clear.zarr", 0.0)
    capsys.readouterr()
    assert script.main([str(source), str(tmp_path / "x"), "--data", clear]) == 2
    assert "no blocked frames" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_train_transition_when_blocked_takes_the_view_from_the_data(tmp_path, capsys):
    from app import cli

    data = str(tmp_path / "duck.zarr")
    collect = ["collect", "--task", "duck", "--episodes", "2", "--image-size", "32"]
    assert cli.main([*collect, "--occlusion-fraction", "1", "--no-progress", "--out", data]) == 0
    train = ["train", "--task", "duck", "--data", data, "--steps", "2", "--no-progress"]
    assert cli.main([*train, "--method", "diffusion_policy", "--out", str(tmp_path / "dp")]) == 0
    dc = [*train, "--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*dc, "--transition-when", "blocked", "--out", str(tmp_path / "dc")]) == 0
    meta = read_checkpoint_config(tmp_path / "dc")
    assert meta["config"]["method_options"]["transition_when"] == "blocked"
    assert meta["blocked_view"]["frames"] >= 1
    assert load_checkpoint(tmp_path / "dc").blocked_view.abs().sum() > 0
    capsys.readouterr()
    image_bc = [*train, "--method", "image_bc", "--transition-when", "blocked"]
    assert cli.main([*image_bc, "--out", str(tmp_path / "bc")]) == 2
    assert "only applies to --method diff_control" in capsys.readouterr().err
    clear = str(tmp_path / "clear.zarr")
    assert cli.main([*collect, "--occlusion-fraction", "0", "--no-progress", "--out", clear]) == 0
    no_board = ["train", "--task", "duck", "--data", clear, "--steps", "2", "--no-progress"]
    no_board += ["--method", "diff_control", "--base", str(tmp_path / "dp")]
    assert cli.main([*no_board, "--transition-when", "blocked", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "needs recorded blocked frames" in err, err


def test_the_bench_times_the_transition_models_path_of_a_gated_diff_control(paper):
    """`diffcontrol bench` feeds frames that are not the board: a gated Diff-Control would
    time its base only, so the bench takes it ungated (the same weights)."""
    from app.bench import load_policies

    timed = load_policies("duck")["diff_control"]
    assert timed.options.transition_when == "always"
    for key, value in paper.state_dict().items():
        assert torch.equal(value, timed.state_dict()[key]), key
    assert paper.ungated() is paper


def test_own_previous_windows_sample_a_mixed_batch_as_the_gated_loop_does(gated):
    """`--own-prev-from` a gated Diff-Control: a batch of training positions mixes clear and
    blocked frames, and each row gets the window the gated policy samples there (its base alone
    where the frame sees, the previous window where blocked), not a refusal."""
    from policy.diff_control import _sample_as_gated

    clear, blocked = _obs(False, seed=1, batch=2), _obs(True, seed=2, batch=2)
    order = torch.tensor([0, 2, 1, 3])  # clear, blocked, clear, blocked
    mixed = {k: torch.cat([clear[k], blocked[k]])[order] for k in clear}
    prev = 0.5 + 0.1 * torch.randn(4, gated.config.window, gated.config.action_dim)
    got = _sample_as_gated(gated, mixed, prev, torch.Generator().manual_seed(7))
    g = torch.Generator().manual_seed(7)  # the clear part first, then the blocked part
    want_clear = gated.sample(clear, 1, None, generator=g)[:, 0]
    want_blocked = gated.sample(blocked, 1, prev[[1, 3]], generator=g)
    torch.testing.assert_close(got[[0, 2]], want_clear)
    torch.testing.assert_close(got[[1, 3]], want_blocked[:, 0])
