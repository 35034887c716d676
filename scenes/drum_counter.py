"""A debounced hit counter: counts strikes of a drumstick, not the bounces within one strike.

A stick that strikes a drum bounces; counting every contact gives 6-9 "hits" for 3 strikes.
Here a hit starts when the head's normal force rises above `start_force` and ends only after
the force has stayed below `end_force` for `quiet_time`. The force must be read every physics
step (500 Hz): a bounce lasts a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class HitCounter:
    """Hysteresis on the drum-head force (N) with a quiet time (s) to end a hit."""

    start_force: float = 2.0
    end_force: float = 0.2
    # 80 ms: the springy head throws a stick pressed onto it back more than 30 ms apart, while
    # two real strikes at 10 Hz control are at least 200 ms apart (down, up, down).
    quiet_time: float = 0.08
    hits: int = 0
    active: bool = False  # inside a hit (force has not been quiet long enough yet)
    quiet_for: float = 0.0  # how long the force has stayed below end_force (s)

    def reset(self) -> None:
        self.hits = 0
        self.active = False
        self.quiet_for = 0.0

    def update(self, force: float, dt: float) -> bool:
        """Feed one physics step's head force; True when this step started a new hit."""
        if force < self.end_force:
            self.quiet_for += dt
        else:
            self.quiet_for = 0.0
        if self.active:
            if self.quiet_for >= self.quiet_time:
                self.active = False
            return False
        if force > self.start_force:
            self.active = True
            self.hits += 1
            return True
        return False
