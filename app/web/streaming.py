"""An adaptive stream rate: draw fewer frames instead of falling behind real time.

The simulation steps at the control rate no matter what; what is sent to the browsers
(body poses, readouts, the camera image) is throttled. The rate drops when a control tick
overruns its budget or the slowest browser has not yet taken the last frames, and climbs
back when there is slack.
"""

from __future__ import annotations

import time


class StreamRate:
    """Decides when the next frame is sent.

    Args:
        max_hz: the most frames per second (the control rate is the useful maximum: the
            world changes only once per control step). 0 pauses streaming.
        min_hz: the rate never adapts below this while streaming is on.
    """

    def __init__(self, max_hz: float, min_hz: float = 1.0) -> None:
        self.min_hz = min_hz
        self.set_max(max_hz)
        self._last_sent = 0.0
        self.frames_sent = 0
        self._window_start = time.monotonic()
        self._window_frames = 0
        self.measured_hz = 0.0

    def set_max(self, max_hz: float) -> None:
        self.max_hz = max(0.0, float(max_hz))
        self.hz = self.max_hz

    @property
    def paused(self) -> bool:
        return self.max_hz <= 0.0

    def due(self, now: float | None = None) -> bool:
        """Whether a frame should be sent now."""
        if self.paused:
            return False
        now = time.monotonic() if now is None else now
        # A little early is fine: ticks jitter by tens of milliseconds on a busy machine.
        return now - self._last_sent >= 0.8 / self.hz

    def sent(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._last_sent = now
        self.frames_sent += 1
        self._window_frames += 1
        if now - self._window_start >= 2.0:
            self.measured_hz = self._window_frames / (now - self._window_start)
            self._window_start, self._window_frames = now, 0

    def feedback(self, busy_fraction: float, backlog: int = 0) -> None:
        """Adapt after a control tick.

        Args:
            busy_fraction: time the tick took over its budget (1.0 = exactly used up).
            backlog: messages the slowest browser has not yet received.
        """
        if self.paused:
            return
        if busy_fraction > 0.9 or backlog > 2000:
            self.hz = max(self.min_hz, self.hz * 0.7)
        elif busy_fraction < 0.6 and backlog < 200:
            self.hz = min(self.max_hz, self.hz * 1.1 + 0.05)
