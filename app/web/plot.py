"""The live plot in the panel: a replan's sampled windows over the window's steps.

One uPlot chart (viser's `gui.add_uplot`). The y value is the task's own quantity (the
drum's tool height above the head, the paper's Fig. 8; the scoop's distance to the duck; the
cosine value), so the two modes are seen without rotating the 3D view: Diffusion Policy's
samples split between striking and hovering where Diff-Control's stay on one.
"""

from __future__ import annotations

import numpy as np
import viser

from app.web.frame import Plan
from app.web.overlays import method_color
from app.web.tasks import TASKS


def _rgba(method: str, alpha: float) -> str:
    r, g, b = method_color(method)
    return f"rgba({r},{g},{b},{alpha})"


class WindowPlot:
    """The chart and what it shows.

    Args:
        server: the viser server (the chart is made in the caller's current GUI container).
    """

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.handle = server.gui.add_uplot(
            data=(np.arange(2, dtype=np.float64), np.zeros(2)),
            series=({"label": "step"}, {"label": "no replan yet", "stroke": "rgba(0,0,0,0)"}),
            title="Sampled windows (after the first replan)",
            legend={"show": False},
            cursor={"show": False},
            scales={"x": {"time": False}},
            axes=(
                {"label": "step of the window"},
                {"label": ""},
            ),
            height=175,
        )
        #: (task, methods and sample counts) of what the chart holds, for tests.
        self.shown: tuple | None = None
        self._plan: Plan | None = None

    def show(self, task: str, plan: Plan | None, labels: dict[str, str]) -> None:
        """Plot `plan`'s windows (both methods with Compare), or an empty chart for None."""
        if plan is self._plan:
            return
        self._plan = plan
        view = TASKS[task]
        if plan is None:
            self.handle.title = f"{view.plot_title} (after the first replan)"
            self.handle.data = (np.arange(2, dtype=np.float64), np.zeros(2))
            self.handle.series = ({"label": "step"}, {"label": "-", "stroke": "rgba(0,0,0,0)"})
            self.shown = None
            return
        target = None if plan.target is None else np.asarray(plan.target)
        sets = [(plan.method, plan.samples)]
        if plan.compare_method is not None and plan.compare_samples is not None:
            sets.append((plan.compare_method, plan.compare_samples))
        steps = plan.samples.shape[1]
        data: list[np.ndarray] = [np.arange(steps, dtype=np.float64)]
        series: list[dict] = [{"label": "step"}]
        # The other method first, the running one on top; its executed window widest.
        for method, samples in reversed(sets):
            values = np.asarray(view.plot_values(np.asarray(samples), target), dtype=np.float64)
            for i, row in enumerate(values):
                chosen = method == plan.method and i == 0
                data.append(row)
                series.append(
                    {
                        "label": f"{labels.get(method, method)} {i + 1}",
                        "stroke": _rgba(method, 1.0 if chosen else 0.55),
                        "width": 3.5 if chosen else 1.5,
                        "points": {"show": False},
                    }
                )
        if view.reference is not None:
            value, label = view.reference
            data.append(np.full(steps, value))
            series.append(
                {"label": label, "stroke": "rgba(90,90,90,0.9)", "width": 1, "dash": [6, 4]}
            )
        self.handle.title = view.plot_title
        self.handle.axes = ({"label": "step of the window"}, {"label": view.plot_axis})
        # Series and data change together: their lengths must match on the page.
        with self.server.atomic():
            self.handle.series = tuple(series)
            self.handle.data = tuple(data)
        self.shown = (task, tuple((m, len(s)) for m, s in sets))
