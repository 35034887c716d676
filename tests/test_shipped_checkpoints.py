"""Every checkpoint shipped under assets/checkpoints/<task>/<method>/ loads as what its folder
says and produces a valid window from a real observation of its task.

Parametrised over the folders that exist; with none shipped the test is reported as skipped.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.checkpoints import REPO_ASSETS

SHIPPED = sorted(p for p in (REPO_ASSETS / "checkpoints").glob("*/*") if p.is_dir())
# The limit on a shipped checkpoint.
MAX_WEIGHTS_BYTES = 10 * 1024 * 1024

PARAMS = [pytest.param(p, id=f"{p.parent.name}-{p.name}") for p in SHIPPED] or [
    pytest.param(
        None,
        marks=pytest.mark.skip(
            reason=f"no checkpoints shipped yet under {REPO_ASSETS}/checkpoints"
        ),
        id="none-shipped",
    )
]


@pytest.fixture(scope="module")
def observations():
    """(task, image size) -> the policy observation at reset(seed=0) (the toy: y = 1)."""
    import scenes
    from app.observation import policy_obs
    from policy.language import get_text_encoder

    cache: dict[tuple[str, int], dict] = {}

    def get(task: str, image_size: int) -> dict:
        if task == "cosine":
            return {"state": np.ones(1, dtype=np.float32)}
        if (task, image_size) not in cache:
            env = scenes.make(task, image_size=image_size)
            try:
                obs, _ = env.reset(seed=0)
                lang = get_text_encoder().encode([env.unwrapped.instruction])[0]
            finally:
                env.close()
            cache[task, image_size] = policy_obs(obs, lang)
        return cache[task, image_size]

    return get


def _task_shape(task: str) -> tuple[int, int, int]:
    """(W, h, A) the task defines."""
    if task == "cosine":
        from scenes.cosine import CosineConfig

        return CosineConfig.window, CosineConfig.execution_horizon, 1
    from scenes import task_config

    tc = task_config(task)
    return tc.window, tc.execution_horizon, 7


@pytest.mark.parametrize("path", PARAMS)
def test_shipped_checkpoint_loads_and_produces_a_valid_window(path: Path, observations):
    from app.checkpoints import load_executor

    task, method = path.parent.name, path.name
    executor = load_executor(task, method, checkpoint=path, seed=0)
    cfg = executor.config
    assert (cfg.method, cfg.task) == (method, task)
    window_size, horizon, action_dim = _task_shape(task)
    assert (cfg.execution_horizon, cfg.action_dim) == (horizon, action_dim)
    if cfg.window != window_size:  # only a fine-tune to another W, from one of the task's W
        start = json.loads((path / "config.json").read_text()).get("init_from")
        windows = []  # the recorded chain of starts (a fine-tune of a fine-tune nests them)
        while isinstance(start, dict):
            windows.append(start.get("window"))
            start = start.get("init_from")
        assert window_size in windows, (
            f"{path} has W = {cfg.window}, the task {window_size}, and records no fine-tune "
            "from a checkpoint of the task's W"
        )

    obs = observations(task, cfg.image_size or 96)
    window = executor.plan(obs)
    assert window.shape == (cfg.window, action_dim)
    assert np.isfinite(window).all()
    # Every method clips to the normaliser's range before un-normalising; fp16 weights and
    # statistics round-trip within a hair of it.
    stats = json.loads((path / "config.json").read_text())["normalizer"]["action"]
    low, high = np.array(stats["min"]), np.array(stats["max"])
    slack = 1e-4 * np.maximum(high - low, 1e-3) + 1e-5
    assert (window >= low - slack).all() and (window <= high + slack).all()
    # A second call is conditioned on the first window (Diff-Control, BC-Z LSTM): still valid.
    again = executor.plan(obs)
    assert again.shape == window.shape and np.isfinite(again).all()


@pytest.mark.parametrize("path", PARAMS)
def test_shipped_checkpoint_is_small_and_has_its_training_log(path: Path):
    assert (path / "model.safetensors").stat().st_size <= MAX_WEIGHTS_BYTES
    log = path / "train_log.jsonl"
    assert log.exists(), f"{path} ships without its training log"
    lines = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    assert lines, f"{log} is empty"
    meta = json.loads((path / "config.json").read_text())
    assert meta["training_steps"] > 0
