"""An adaptive stream rate: draw fewer frames instead of falling behind real time.

The simulation steps at the control rate no matter what; what is sent to the browsers
(body poses, readouts, the camera image) is throttled. The rate follows what the browsers
actually draw: each page runs a small script (`BROWSER_REPORT_JS`) that counts its animation
frames and reads the number of the last frame it has applied (a marker sent with every
frame), and reports both once a second. The rate drops when the slowest page falls behind
the frames sent, draws fewer frames than are sent, or a control tick overruns its budget,
and climbs back when there is slack.
"""

from __future__ import annotations

import re
import threading
import time

#: The element the frame number travels in (an HTML GUI element, updated with every frame).
FRAME_MARKER_ID = "diffcontrol-frame"

#: Installed once in every page. `%(uuid)s` is the hidden text widget the report goes to.
#: viser exposes its message sender as `window.__viserMutable` (its own end-to-end tests use
#: it); without it the page simply sends nothing and the rate falls back to the server's view.
BROWSER_REPORT_JS = """
(function () {
  if (window.__diffcontrolReport) return;
  window.__diffcontrolReport = true;
  let frames = 0;
  let last = performance.now();
  function tick() { frames += 1; requestAnimationFrame(tick); }
  requestAnimationFrame(tick);
  setInterval(function () {
    const viewer = window.__viserMutable;
    if (!viewer || !viewer.sendMessage) return;
    const now = performance.now();
    const marker = document.getElementById("%(marker)s");
    const frame = marker ? Number(marker.dataset.frame) : -1;
    const fps = (1000 * frames) / Math.max(1, now - last);
    frames = 0;
    last = now;
    viewer.sendMessage({
      type: "GuiUpdateMessage",
      uuid: "%(uuid)s",
      updates: { value: "fps=" + fps.toFixed(2) + " frame=" + frame },
    });
  }, 1000);
})();
"""

_REPORT = re.compile(r"^fps=(\d{1,4}(?:\.\d{1,3})?) frame=(-?\d{1,12})$")
#: A report older than this is from a page that went away. (A page drawing a frame every few
#: seconds also runs its report timer that rarely: keep its last word that long.)
REPORT_TTL_S = 30.0


def is_report(text: str) -> bool:
    return _REPORT.match(text) is not None


def frame_marker_html(seq: int) -> str:
    return f'<span id="{FRAME_MARKER_ID}" data-frame="{int(seq)}"></span>'


class BrowserReports:
    """The latest drawing report of every connected page (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._reports: dict[int, tuple[float, float, int]] = {}

    def report(self, client_id: int, text: str, now: float | None = None) -> bool:
        """Record `text` ("fps=<rate> frame=<n>") from a page; False (ignored) if malformed."""
        match = _REPORT.match(str(text)[:64])
        if match is None:
            return False
        fps = min(240.0, float(match.group(1)))
        frame = int(match.group(2))
        with self._lock:
            self._reports[int(client_id)] = (
                time.monotonic() if now is None else now,
                fps,
                frame,
            )
        return True

    def forget(self, client_id: int) -> None:
        with self._lock:
            self._reports.pop(int(client_id), None)

    def slowest(self, now: float | None = None) -> tuple[float, int] | None:
        """(drawing rate, last applied frame) of the slowest fresh report, or None."""
        now = time.monotonic() if now is None else now
        with self._lock:
            fresh = [
                (fps, frame)
                for (t, fps, frame) in self._reports.values()
                if now - t <= REPORT_TTL_S
            ]
        if not fresh:
            return None
        return min(fresh, key=lambda r: (r[1], r[0]))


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
        #: The slowest page's drawing rate at the last feedback (None: no page reports).
        self.browser_hz: float | None = None
        #: Why the rate is below the maximum, for the panel ("" when it is not).
        self.limited_by = ""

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

    def feedback(
        self,
        busy_fraction: float,
        backlog: int = 0,
        browser: tuple[float, int] | None = None,
        sent_seq: int | None = None,
    ) -> None:
        """Adapt after a control tick.

        Args:
            busy_fraction: time the tick took over its budget (1.0 = exactly used up).
            backlog: messages the slowest browser has not yet been sent.
            browser: (drawing rate, last applied frame number) of the slowest page.
            sent_seq: number of the last frame sent (compared with the page's).
        """
        if self.paused:
            return
        ceiling = self.max_hz
        behind = False
        self.browser_hz = None
        if browser is not None:
            fps, frame = browser
            self.browser_hz = fps
            # A page cannot show more frames than it draws; leave it some slack.
            ceiling = min(ceiling, max(self.min_hz, 0.7 * fps))
            # Frames sent but not yet applied: the page queues them and lags the world.
            if sent_seq is not None and frame >= 0:
                behind = sent_seq - frame > max(3.0, 1.5 * self.hz)
        if busy_fraction > 0.9 or backlog > 2000 or behind:
            self.hz = max(self.min_hz, self.hz * 0.7)
        elif busy_fraction < 0.6 and backlog < 200:
            self.hz = self.hz * 1.1 + 0.05
        self.hz = max(min(self.hz, ceiling), min(self.min_hz, self.max_hz))
        if self.hz >= self.max_hz - 1e-6:
            self.limited_by = ""
        elif behind or (self.browser_hz is not None and ceiling < self.max_hz):
            self.limited_by = "browser"
        else:
            self.limited_by = "server"
