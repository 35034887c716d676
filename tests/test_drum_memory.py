"""scripts/drum_memory.py: what a one-window memory can know of the drum's count."""

from __future__ import annotations

import numpy as np

from tests.policy_helpers import load_script


def _module():
    return load_script("drum_memory")


def _episode(m, approach: int, wait: int, gaps: list[int], rest: int = 30) -> np.ndarray:
    """Phases of a scripted episode: approach, wait, strikes (3 steps each) with the given
    hover gaps between them, then the rest."""
    phase = [m.APPROACH] * approach + [m.HOVER] * wait
    for gap in [*gaps, None]:
        phase += [m.STRIKE] * 3
        if gap is not None:
            phase += [m.HOVER] * gap
    return np.array(phase + [m.HOVER] * rest, dtype=np.int8)


def test_a_window_inside_the_strikes_leaves_the_count_open_and_a_longer_one_does_not():
    m = _module()
    # Five strikes 4-5 steps apart, started at different phases of the 8-step replanning:
    # some previous windows of 16 steps fall inside the run of strikes, seeing neither the
    # wait before the first nor the rest after the last.
    episodes = [(_episode(m, 10, wait, [1, 2, 1, 2]), 5) for wait in range(3, 11)]
    episodes += [(_episode(m, 10, wait, [2, 1, 2, 1]), 5) for wait in range(3, 11)]
    short = m.analyse(episodes, window=16, horizon=8)[5]
    long = m.analyse(episodes, window=32, horizon=8)[5]
    assert short["ambiguous"] > 0
    assert short["decidable"] < short["episodes"]
    assert long["ambiguous"] == 0
    assert long["decidable"] == long["episodes"]
    # without the previous window the count cannot be carried at all
    blind = m.analyse(episodes, window=16, horizon=8, stateless=True)[5]
    assert blind["decidable"] == 0


def test_the_shape_of_a_window_ignores_the_random_gaps_but_not_the_long_wait():
    m = _module()
    a = _episode(m, 0, 0, [1, 2])[:12]
    b = _episode(m, 0, 0, [2, 1])[:12]
    assert m.shape(a) == m.shape(b)
    strike, hover = [m.STRIKE] * 3, [m.HOVER]
    between = np.array(strike + hover * 1 + strike + hover * 5, dtype=np.int8)
    waited = np.array(strike + hover * 4 + strike + hover * 5, dtype=np.int8)
    assert m.shape(waited) != m.shape(between)


def test_a_missing_dataset_is_a_message_not_a_traceback(tmp_path, capsys):
    m = _module()
    assert m.main(["--data", str(tmp_path / "none.zarr")]) == 2
    assert "No dataset" in capsys.readouterr().err
