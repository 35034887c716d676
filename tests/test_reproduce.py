"""The evaluation commands end to end on tiny, untrained checkpoints of the real classes.

`diffcontrol eval` on duck and drum (two trials, --json), its refusal of an unrelated
instruction, and `diffcontrol reproduce --quick` (`python -m app.reproduce`) writing the table, results.json and the
figures, with finished pieces cached so that a rerun does not redo them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))"]
METRIC_KEYS = ("success_rate", "duration_mean", "duration_se", "execution_gap_mean",
               "execution_gap_se")  # fmt: skip
# 32-pixel frames: the camera render is most of a rollout's time on a CPU.
IMAGE_SIZE = 32


def make_tiny_checkpoint(assets: Path, task: str, method: str, seed: int = 0) -> Path:
    """An untrained, very small policy saved where app.checkpoints looks for it."""
    import torch

    from policy.checkpoint import save_checkpoint
    from policy.config import PolicyConfig
    from policy.registry import build_policy

    torch.manual_seed(seed)
    options = {
        "diffusion_policy": {"unet": {"down_dims": [16, 32], "step_embed_dim": 16},
                             "num_train_timesteps": 20, "inference_steps": 3},
        "diff_control": {"unet": {"down_dims": [16, 32], "step_embed_dim": 16},
                         "num_train_timesteps": 20, "inference_steps": 3},
        "image_bc": {"image_dim": 32, "film_dim": 16, "hidden_dim": 64},
    }[method]  # fmt: skip
    config = PolicyConfig(
        method=method,
        task=task,
        action_dim=7,
        window=16,
        execution_horizon=8,
        state_dim=7,
        image_size=IMAGE_SIZE,
        lang_dim=384,
        vision_width=8,
        method_options=options,
    )
    policy = build_policy(config)
    # Actions near the arm's start pose, so that rollouts stay inside the workspace.
    rng = np.random.default_rng(seed)
    values = np.array([0.45, 0.0, 0.3, 0.0, 0.0, 0.0, 0.5]) + 0.05 * rng.normal(size=(64, 7))
    policy.fit_normalizers(values, values)
    return save_checkpoint(assets / "checkpoints" / task / method, policy, training_steps=1)


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("assets")
    # Duck: one method (a duck rollout runs the full 15 s); drum: the two diffusion methods,
    # whose sampling the drum figure compares. The other methods stay "not trained".
    for seed, (task, method) in enumerate(
        (("duck", "diff_control"), ("drum", "diffusion_policy"), ("drum", "diff_control"))
    ):
        make_tiny_checkpoint(root, task, method, seed=seed)
    return root


def _env(assets: Path) -> dict[str, str]:
    return {**os.environ, "DIFFCONTROL_ASSETS": str(assets), "OMP_NUM_THREADS": "1"}


def test_two_trial_eval_of_each_task_prints_its_metrics_as_json(assets):
    # Both tasks at once: two processes for the two cores.
    procs = {
        task: subprocess.Popen(
            [
                *CLI,
                "eval",
                "--task",
                task,
                "--method",
                "diff_control",
                "--trials",
                "2",
                "--json",
                "--checkpoint",
                str(assets / "checkpoints" / task / "diff_control"),
            ],
            cwd=REPO,
            env=_env(assets),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for task in ("duck", "drum")
    }
    for task, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr[-2000:]
        result = json.loads(stdout.strip().splitlines()[-1])
        assert result["task"] == task and result["method"] == "diff_control"
        metrics = result["metrics"]
        for key in METRIC_KEYS:
            assert np.isfinite(metrics[key]), (key, metrics)
        assert metrics["trials"] == 2 and metrics["seeds"] == [10_000, 10_001]
        assert metrics["success_rate"] * 2 in (0.0, 1.0, 2.0)  # a share of the two episodes
        # Every episode lasts at least one window's executed actions and at most the limit.
        assert 0.8 - 1e-6 <= metrics["duration_mean"] <= {"duck": 15.0, "drum": 12.0}[task] + 1e-6
        # Diff-Control's consecutive windows never agree exactly where they overlap.
        assert metrics["execution_gap_mean"] > 0.0


def test_unrelated_instruction_is_refused_with_one_line(assets):
    res = subprocess.run(
        # (the duck: on the drum a sentence without a strike count is refused for that first)
        [*CLI, "eval", "--task", "duck", "--method", "diff_control", "--trials", "1",
         "--instruction", "what is the weather", "--checkpoint",
         str(assets / "checkpoints" / "duck" / "diff_control")],
        cwd=REPO, env=_env(assets), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert "does not sound like this task" in lines[0]


def test_help_lists_the_options():
    res = subprocess.run(
        [sys.executable, "-m", "app.reproduce", "--help"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0
    for option in ("--trials", "--occlusion-trials", "--move-trials", "--methods", "--tasks",
                   "--out", "--quick", "--fresh"):  # fmt: skip
        assert option in res.stdout


def test_unknown_experiment_is_one_line_exit_2_and_nothing_is_written(assets, tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "app.reproduce", "--experiments", "count_3", "--out",
         str(tmp_path / "out")],
        cwd=REPO, env=_env(assets), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2
    (line,) = res.stderr.strip().splitlines()
    assert "Unknown experiment(s) count_3; expected eval," in line and "held_out_5" in line
    assert not (tmp_path / "out").exists()


def test_unknown_method_is_one_line_exit_2(assets, tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "app.reproduce", "--methods", "gpt", "--out", str(tmp_path)],
        cwd=REPO, env=_env(assets), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode == 2
    from app.catalogue import METHODS

    assert res.stderr.strip().splitlines() == [
        f"diffcontrol reproduce: error: Unknown method(s) gpt; expected {', '.join(METHODS)}."
    ]


def test_quick_reproduction_writes_table_json_and_figures_and_caches(assets, tmp_path, monkeypatch):
    from app import reproduce

    monkeypatch.setenv("DIFFCONTROL_ASSETS", str(assets))
    out = tmp_path / "results"
    from app.catalogue import METHODS

    paper_methods = [m for m, info in METHODS.items() if info.paper]  # Table II's five
    argv = ["--quick", "--trials", "1", "--occlusion-trials", "1", "--move-trials", "1",
            "--samples", "3", "--out", str(out), "--no-progress", "--no-counts",
            "--methods", *paper_methods]  # fmt: skip
    assert reproduce.main(argv) == 0

    results = json.loads((out / "results.json").read_text())
    assert results["machine"]["cpu_count"] == os.cpu_count()
    assert "--quick" in results["command"] and results["date"]
    rows = results["results"]
    assert set(rows) == {"diff_control", "diffusion_policy"}
    assert rows["diff_control"]["duck"]["trials"] == 1
    assert rows["diff_control"]["duck_occluded"]["occluded_from_step"] is not None
    assert rows["diff_control"]["duck_moved"]["duck_moved_at_step"] is not None
    assert len(rows["diff_control"]["duck_moved"]["duck_moves_cm"]) == 1
    assert rows["diffusion_policy"]["drum"]["seeds"] == [10_000]
    assert results["not_trained"]["duck"].keys() == set(paper_methods) - {"diff_control"}
    # Fig. 8's data: 3 windows of W = 16 steps per moment, the strike fraction a fraction.
    for method in ("diffusion_policy", "diff_control"):
        for moment in ("before", "after"):
            data = results["drum_sampling"][method][moment]
            assert np.asarray(data["samples_z_cm"]).shape == (3, 16)
            assert 0.0 <= data["strike_fraction"] <= 1.0
    after = results["drum_sampling"]["diff_control"]["after"]
    # The expert rests after its third strike: its own window stays above the threshold.
    assert min(after["expert_z_cm"]) > after["strike_below_cm"]
    assert min(results["drum_sampling"]["diff_control"]["before"]["expert_z_cm"]) < 0.5

    table = (out / "table.md").read_text()
    assert table.count("not trained") >= 4 and "Diff-Control" in table and "84%" in table
    names = {p.name for p in out.glob("*.png")}
    assert names == {"success.png", "execution_gap.png", "drum_sampling.png", "occlusion.png",
                     "duck_moved.png"}  # fmt: skip
    for name in names:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # 3 evaluations, 1 occluded and 1 moved-duck evaluation and 2 sampling runs.
    assert len(list((out / "cache").glob("*.json"))) == 7

    # A rerun reuses every finished piece: the cached metrics come back unchanged.
    assert reproduce.main(argv) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["results"]["diff_control"]["duck"]["from_cache"] is True
    assert (
        again["results"]["diff_control"]["duck"]["success_rate"]
        == rows["diff_control"]["duck"]["success_rate"]
    )


def test_the_counting_experiment_runs_every_count_and_writes_its_table_and_figure(
    assets, tmp_path, monkeypatch
):
    from app import reproduce
    from scenes.drum_instructions import COUNTS

    monkeypatch.setenv("DIFFCONTROL_ASSETS", str(assets))
    out = tmp_path / "results"
    argv = ["--tasks", "drum", "--methods", "diffusion_policy", "--trials", "1",
            "--count-trials", "1", "--held-out-trials", "1", "--samples", "2",
            "--out", str(out), "--no-progress"]  # fmt: skip
    assert reproduce.main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    row = results["results"]["diffusion_policy"]
    for n in COUNTS:
        trained = row["drum" if n == 3 else f"drum_count{n}"]
        held_out = row[f"drum_held_out{n}"]
        assert trained.get("target_hits", 3) == n and held_out["target_hits"] == n
        assert held_out["phrasings"] == "held_out" and "phrasings" not in trained
        assert held_out["trials"] == trained["trials"] == 1
    assert "drum_count3" not in row  # N = 3 is Table II's drum column, not run twice
    table = (out / "counts.md").read_text()
    assert "Diffusion Policy" in table and "held-out N = 5" in table
    assert (out / "counts.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "counts.png" in results["figures"]


def _tiny_bid_executor(candidates: int = 6, keep: int = 2):
    """BID (backward coherence alone) around a tiny untrained Diffusion Policy, no language."""
    from policy.bid import BidOptions, BidPolicy
    from policy.config import PolicyConfig
    from policy.registry import build_policy
    from policy.runner import WindowExecutor

    config = PolicyConfig(
        method="diffusion_policy", task="drum", action_dim=7, window=16, execution_horizon=8,
        state_dim=7, image_size=IMAGE_SIZE, lang_dim=None, vision_width=8,
        method_options={"unet": {"down_dims": [16, 32], "step_embed_dim": 16},
                        "num_train_timesteps": 20, "inference_steps": 3},
    )  # fmt: skip
    strong = build_policy(config)
    rng = np.random.default_rng(0)
    values = np.array([0.45, 0.0, 0.3, 0.0, 0.0, 0.0, 0.5]) + 0.05 * rng.normal(size=(64, 7))
    strong.fit_normalizers(values, values)
    options = BidOptions(candidates=candidates, keep=keep, forward_contrast=False)
    return WindowExecutor(BidPolicy(strong, None, options), seed=0)


def _fake_moments() -> dict:
    rng = np.random.default_rng(3)
    pose = np.array([0.45, 0.0, 0.3, 0.0, 0.0, 0.0, 0.5], dtype=np.float32)
    moment = {
        "step": 20,
        "obs": {"image": rng.integers(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
                "ee_pose": pose},
        "prev_window": np.tile(pose, (16, 1)),
        "expert_window": np.tile(pose, (16, 1)),
        "hover_z": 0.3,
    }  # fmt: skip
    return {"moments": {"before": moment, "after": moment}, "head_z": 0.25,
            "instruction": "hit the drum three times", "seed": 0}  # fmt: skip


def test_drum_sampling_records_bids_decisions_and_the_figure_draws_one(monkeypatch):
    """BID's samples are its executed windows; each moment also holds the first decision's
    ranked candidates and how many it kept, and the figure gives that decision a column in
    three strokes: set-aside candidates thin, kept medium, executed thick."""
    import matplotlib.pyplot as plt

    from app import figures
    from app.reproduce import drum_sampling

    executor = _tiny_bid_executor(candidates=6, keep=2)
    sampling = drum_sampling(executor, _fake_moments(), num_samples=3, seed=0)
    for moment in ("before", "after"):
        data = sampling[moment]
        d = data["decision"]
        assert np.asarray(data["samples_z_cm"]).shape == (3, 16)
        assert np.asarray(d["candidates_z_cm"]).shape == (6, 16)
        assert d["kept"] == 2 and d["candidates"] == 6 and d["decisions"] == 3
        # The first ranked candidate is the first decision's executed window.
        assert np.allclose(d["candidates_z_cm"][0], data["samples_z_cm"][0], atol=1e-3)
        for key in ("candidate_strike_fraction", "kept_strike_fraction"):
            assert 0.0 <= d[key] <= 1.0
        assert d["executed_strike_fraction"] == data["strike_fraction"]

    fig, ax = plt.subplots()
    drawn = figures.decision_panel(ax, sampling["before"]["decision"])
    assert drawn == {"candidates": 4, "kept": 1, "executed": 1}
    widths = sorted({line.get_linewidth() for line in ax.get_lines()})
    assert widths == sorted(w for w, _, _ in figures.DECISION_STROKES.values())
    plt.close(fig)

    # Beside BID's own column (its executed windows), a column of one decision.
    plain = {k: {key: v for key, v in m.items() if key != "decision"} for k, m in sampling.items()}
    shown = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: shown.append(fig))
    figures.sampling_figure(
        {"diffusion_policy": plain, "bid": sampling}, ["diffusion_policy", "bid"], "unused.png"
    )
    titles = [ax.get_title() for ax in shown[0].axes if ax.get_title()]
    assert titles[0] == "Diffusion Policy" and titles[1] == "BID (executed windows)"
    assert titles[2].startswith("BID: one decision") and len(shown[0].axes) == 6
    plt.close(shown[0])


def test_sampling_pieces_cached_before_the_decisions_were_recorded_are_redone():
    from app.reproduce import SAMPLING_VERSION, Piece, stale_sampling

    sampling, evaluation = Piece("sampling", "drum", "bid", 10), Piece("eval", "drum", "bid", 25)
    assert stale_sampling(sampling, {"sampling": {}})  # no version: written before it existed
    assert stale_sampling(sampling, {"sampling_version": SAMPLING_VERSION - 1})
    assert not stale_sampling(sampling, {"sampling_version": SAMPLING_VERSION})
    assert not stale_sampling(evaluation, {"metrics": {}})


def test_hover_moments_are_cut_with_the_policys_own_window():
    """A W = 24 policy (the drum's shipped diffusion policies) is conditioned on 24-step
    previous windows of the expert; by default the task's W (16)."""
    from app.reproduce import hover_moments

    for window in (None, 24):
        moments = hover_moments(32, window=window, horizon=8)["moments"]
        for m in moments.values():
            assert m["prev_window"].shape == (window or 16, 7)
            assert m["expert_window"].shape == (window or 16, 7)
