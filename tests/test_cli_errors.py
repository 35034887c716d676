"""Bad input to the command line ends in one line, not a traceback."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.mark.parametrize(
    "argv",
    [
        ["eval", "--task", "drum", "--method", "diff_control", "--seed", "-20000"],
        ["eval", "--task", "drum", "--method", "diff_control", "--seed", str(2**64)],
        ["train", "--task", "cosine", "--method", "diffusion_policy", "--out", "x", "--seed", "-1"],
        ["collect", "--task", "drum", "--out", "x.zarr", "--seed", "1.5"],
    ],
)
def test_a_seed_out_of_range_is_an_argument_error(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "argument --seed: should be" in err.splitlines()[-1] and "Traceback" not in err


def test_an_unwritable_collect_out_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    assert main(["collect", "--task", "drum", "--out", str(blocker / "d.zarr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot create --out" in err[0], err


def test_collect_refuses_to_resume_with_another_seed(tmp_path, capsys):
    out = str(tmp_path / "d.zarr")
    args = ["collect", "--task", "drum", "--image-size", "16", "--no-progress", "--out", out]
    assert main([*args, "--episodes", "1", "--seed", "5"]) == 0
    capsys.readouterr()
    assert main([*args, "--episodes", "2", "--seed", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "collected from --seed 5; resume it with --seed 5" in err[0], err


def test_eval_refuses_a_contrary_instruction_as_the_demo_does(capsys):
    # `diffcontrol eval --instruction` goes through the panel's gate (TaskView.check): a
    # sentence nearer one of the task's contrary goals than to every trained phrasing is
    # refused before any checkpoint is loaded, not read as the training instruction.
    argv = ["eval", "--task", "duck", "--method", "diff_control", "--trials", "1",
            "--instruction", "drown the duck", "--no-progress"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sounds like" in err[0] and "drown the duck" in err[0], err
