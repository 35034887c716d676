"""`kill -INT` stops a backgrounded `collect` or `train`, which inherit SIGINT ignored (as a
non-interactive shell starts a background job), with the message on a line of its own."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))"]


def interrupt_once_the_bar_shows(
    args: list[str], bar: str, timeout: float = 240
) -> tuple[int, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl")
    proc = subprocess.Popen(
        [*CLI, *args],
        cwd=REPO,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    watchdog = threading.Timer(timeout, proc.kill)  # an ignored SIGINT must not hang the test
    watchdog.start()
    seen = b""
    try:
        while bar.encode() not in seen:
            chunk = proc.stderr.read1(4096)
            if not chunk:
                break
            seen += chunk
        proc.send_signal(signal.SIGINT)
        rest = proc.stderr.read()
        proc.wait()
    finally:
        watchdog.cancel()
    return proc.returncode, (seen + rest).decode(errors="replace")


def test_kill_int_stops_a_background_train(tmp_path):
    code, err = interrupt_once_the_bar_shows(
        [
            "train",
            "--task",
            "cosine",
            "--method",
            "diffusion_policy",
            "--out",
            str(tmp_path),
            "--steps",
            "100000",
            "--episodes",
            "8",
            "--batch-size",
            "16",
        ],
        bar="/100000",
    )
    assert code == 130, err[-2000:]
    assert "\ndiffcontrol train: interrupted\n" in err, err[-500:]
    assert "Traceback" not in err


def test_kill_int_stops_a_background_collect(tmp_path):
    code, err = interrupt_once_the_bar_shows(
        [
            "collect",
            "--task",
            "drum",
            "--episodes",
            "3",
            "--image-size",
            "16",
            "--out",
            str(tmp_path / "d.zarr"),
        ],
        bar="collect drum",
    )
    assert code == 130, err[-2000:]
    assert "\ndiffcontrol collect: interrupted\n" in err, err[-500:]
    assert "Traceback" not in err
