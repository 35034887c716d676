"""The command line: help, the toy evaluation on the shipped checkpoints, clear errors."""

import json
import subprocess
import sys

import pytest

from app.checkpoints import checkpoint_dir


def cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def test_help_lists_every_subcommand():
    proc = cli("--help")
    assert proc.returncode == 0
    for name in ("demo", "collect", "train", "eval", "bench"):
        assert name in proc.stdout


@pytest.mark.parametrize(
    "args,message",
    [
        (
            (
                "eval",
                "--task",
                "cosine",
                "--method",
                "diff_control",
                "--checkpoint",
                "/nonexistent",
            ),
            "No checkpoint at /nonexistent",
        ),
        (
            ("train", "--task", "duck", "--method", "diffusion_policy", "--out", "/tmp/x"),
            "--data is required",
        ),
        (
            ("eval", "--task", "cosine", "--method", "diff_control", "--occlude"),
            "apply to duck and drum",
        ),
        (
            (
                "train",
                "--task",
                "cosine",
                "--method",
                "diffusion_policy",
                "--out",
                "/tmp/x",
                "--device",
                "cuda:7",
            ),
            "no CUDA GPU",
        ),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(args, message):
    proc = cli(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_unknown_method_is_refused_by_the_parser():
    proc = cli("eval", "--task", "cosine", "--method", "gpt4")
    assert proc.returncode == 2 and "invalid choice: 'gpt4'" in proc.stderr


def test_a_checkpoint_for_another_method_is_refused(tmp_path):
    from policy.checkpoint import save_checkpoint
    from tests.policy_helpers import tiny_policy

    save_checkpoint(tmp_path / "dp", tiny_policy())
    proc = cli(
        "eval", "--task", "cosine", "--method", "diff_control", "--checkpoint", str(tmp_path / "dp")
    )
    assert proc.returncode == 2 and "method 'diffusion_policy', not 'diff_control'" in proc.stderr


SHIPPED = [
    m
    for m in ("diffusion_policy", "diff_control")
    if (checkpoint_dir("cosine", m) / "config.json").exists()
]


@pytest.mark.skipif(len(SHIPPED) < 2, reason="the cosine checkpoints are not in assets/ yet")
def test_shipped_cosine_checkpoints_show_the_papers_point():
    """Diffusion Policy is bimodal at an ambiguous observation; Diff-Control takes the true
    direction (the README's table comes from the same command)."""
    metrics = {}
    for method in ("diffusion_policy", "diff_control"):
        proc = cli("eval", "--task", "cosine", "--method", method, "--samples", "10", "--json")
        assert proc.returncode == 0, proc.stderr[-1000:]
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        assert result["task"] == "cosine" and result["method"] == method
        metrics[method] = result["metrics"]
    assert metrics["diffusion_policy"]["mode_split"] > 0.3
    assert metrics["diff_control"]["correct_mode_rate"] >= 0.95
    assert metrics["diff_control"]["rmse"] < metrics["diffusion_policy"]["rmse"]
