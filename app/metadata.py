"""Where a result came from: the command, the date, the machine, its load and the git commit.

Every results file the app writes (`diffcontrol reproduce`, `diffcontrol cosine-report`)
carries `run_metadata(...)`, so a figure in the docs can be traced to the command and the
machine that made it.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def machine() -> dict:
    """The platform, CPU count, Python, torch threads setting and the load average now."""
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average": load,
    }


def git() -> dict:
    """{"commit": full hash or None, "dirty": tracked files changed (None if unknown)}."""

    def run(*cmd: str) -> str | None:
        try:
            res = subprocess.run(
                ["git", *cmd], cwd=REPO, capture_output=True, text=True, timeout=20
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    status = run("status", "--porcelain", "--untracked-files=no")
    return {
        "commit": run("rev-parse", "HEAD"),
        "dirty": bool(status) if status is not None else None,
    }


def run_metadata(command: str) -> dict:
    """{"command", "date" (UTC, ISO 8601), "machine", "git"} for a results file."""
    return {
        "command": command,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": machine(),
        "git": git(),
    }
