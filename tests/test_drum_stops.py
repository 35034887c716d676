"""scripts/drum_stops.py: counting a drum policy's commanded strikes and where it stopped."""

from __future__ import annotations

import numpy as np

from tests.policy_helpers import load_script


def _module():
    return load_script("drum_stops")


def test_commanded_strikes_counts_runs_below_the_head():
    m = _module()
    hover, head = 0.30, 0.25
    # approach from above, two strikes of two steps below the head, one that only reaches it
    z = [0.40, 0.35, hover, hover, 0.27, 0.24, 0.23, 0.27, hover, 0.27, 0.24, hover, 0.26, hover]
    assert m.commanded_strikes(np.array(z), head) == 2
    assert m.commanded_strikes(np.array([0.2, 0.2, hover, 0.2]), head) == 2  # starts below
    assert m.commanded_strikes(np.full(8, hover), head) == 0


def test_first_stop_reads_the_previous_window_of_the_first_strikeless_plan_after_a_hit():
    m = _module()
    # (hits, previous window strikes, new window strikes); asked for 5
    before_any_hit = (0, False, False)  # the approach: not a stop
    assert (
        m.first_stop([before_any_hit, (1, False, True), (3, True, False), (3, False, False)], 5)
        is True
    )
    assert m.first_stop([(0, True, True), (2, False, False)], 5) is False
    assert m.first_stop([(0, False, True), (2, True, True), (5, True, False)], 5) is None  # done
