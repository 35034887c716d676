"""The policies' plans drawn in the scene as the tool tip's future paths.

At each replanning step: the N windows the running policy sampled, with `Compare` the other
policy's windows from the same observation, the window generated h steps earlier (the
condition of Diff-Control's transition model) and the path the tool has executed. Lines are
a fixed number of pixels wide (readable at any zoom), each window's end is marked with a
dot, the executed window is drawn wider, and a label at each set's end names the method.
MuJoCo's tools (the ladle's bowl, the drumstick) would hide paths drawn where the tool tip
is, so every overlay is drawn a few centimetres towards the viewer (`offset`).
Each set is one node, so a replan costs a handful of messages.

A set that comes with a `Selection` (BID's: its candidates ranked) is drawn in three strokes:
the candidates it set aside thin and faint, the ones it kept (closest to the previous window)
at the samples' width, and the one it executed (or, for Compare, would execute) thickest.
`selection_legend` words the panel's legend lines for such a set, listing only the strokes
that are drawn.
"""

from __future__ import annotations

import numpy as np
import viser

from app import catalogue
from app.web.frame import Plan

#: RGB per method, and the name of the colour the legend uses (the catalogue's).
METHOD_COLORS: dict[str, tuple[tuple[int, int, int], str]] = {
    name: (catalogue.method(name).colour, catalogue.method(name).colour_name)
    for name in (*catalogue.method_names(), "expert")
}
EXECUTED_COLOR = ((20, 20, 20), "black")
#: Not pink: BID (magenta) would be told apart from its own condition only by width.
PREVIOUS_COLOR = ((150, 90, 20), "brown")
#: Widths in screen pixels.
SAMPLE_PX = 4.0
CHOSEN_PX = 7.0
#: A picking method's candidates that it set aside: thin, and faded towards white by this much.
CANDIDATE_PX = 1.5
CANDIDATE_FADE = 0.6
PATH_PX = 4.0
PREVIOUS_PX = 5.0
#: Diameter of the dot at each window's end, metres.
END_DOT = 0.009


def method_color(method: str) -> tuple[int, int, int]:
    return METHOD_COLORS.get(method, ((120, 120, 120), "grey"))[0]


def color_name(method: str) -> str:
    return METHOD_COLORS.get(method, ((120, 120, 120), "grey"))[1]


def faint(color) -> tuple[int, int, int]:
    """`color` faded towards white (the set-aside candidates' stroke)."""
    rgb = np.asarray(color, dtype=float)
    return tuple(int(round(v)) for v in rgb + CANDIDATE_FADE * (255.0 - rgb))


def selection_legend(
    method: str, label: str, n: int, selection, compare: bool = False
) -> list[str]:
    """The legend lines of a set drawn with a `Selection` (N = `n` ranked candidates), one per
    stroke that is drawn."""
    colour = color_name(method)
    kept = max(1, min(int(selection.kept), n))
    pick = "would execute (Compare)" if compare else "executed"
    lines = [f"{colour}, thickest: the window {label} {pick}"]
    if kept == n and n > 1:
        lines.append(
            f"{colour}: the other {n - 1} of its {n} candidates (no previous window to keep "
            "by: all stay in the running)"
        )
    elif kept > 1:
        lines.append(
            f"{colour}: the {kept - 1} other candidates it kept (closest to the previous window)"
        )
    if n > kept:
        lines.append(f"faint {colour}, thin: the {n - kept} of its {n} candidates it set aside")
    return lines


def window_segments(windows: np.ndarray) -> np.ndarray:
    """(N, W, >=3) windows of tool poses -> (N * (W - 1), 2, 3) line segments."""
    xyz = np.asarray(windows, dtype=np.float32)[..., :3]
    if xyz.ndim == 2:
        xyz = xyz[None]
    return np.stack([xyz[:, :-1], xyz[:, 1:]], axis=2).reshape(-1, 2, 3)


def path_segments(points: np.ndarray) -> np.ndarray:
    """(T, 3) path -> (T - 1, 2, 3) segments."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return np.stack([points[:-1], points[1:]], axis=1)


class PlanOverlay:
    """Scene nodes for the sampled windows, the previous window and the executed path.

    Args:
        server: where to draw.
        root: scene-tree prefix of the nodes.
    """

    def __init__(self, server: viser.ViserServer, root: str = "/plans") -> None:
        self.server = server
        self.root = root
        self.offset = np.zeros(3, dtype=np.float32)
        self._nodes: dict[str, object] = {}
        #: Line segments (or dots, labels) per drawn set: what is on screen, for tests.
        self.visible_sets: dict[str, int] = {}
        #: (RGB, screen px) of each drawn line set, for tests.
        self.strokes: dict[str, tuple[tuple[int, ...], float]] = {}
        self._plan: Plan | None = None

    def set_offset(self, offset: np.ndarray) -> None:
        """Draw every overlay shifted by `offset` (3,) metres (towards the viewer)."""
        self.offset = np.asarray(offset, dtype=np.float32)
        if self._plan is not None:
            plan, self._plan = self._plan, None
            self.show_plan(plan)

    # ---- node helpers -------------------------------------------------------------------
    def _lines(self, key: str, segments: np.ndarray, color, px: float) -> None:
        if len(segments) == 0:
            self._clear(key)
            return
        # Same name replaces the node in every browser: one message per set.
        self._nodes[key] = self.server.scene.add_line_segments(
            f"{self.root}/{key}",
            points=segments + self.offset,
            colors=np.broadcast_to(np.array(color, dtype=np.uint8), segments.shape).copy(),
            thickness=px,
            thickness_units="screen",
        )
        self.visible_sets[key] = len(segments)
        self.strokes[key] = (tuple(int(v) for v in color), float(px))

    def _dots(self, key: str, points: np.ndarray, color) -> None:
        self._nodes[key] = self.server.scene.add_point_cloud(
            f"{self.root}/{key}",
            points=np.asarray(points, dtype=np.float32) + self.offset,
            colors=np.array(color, dtype=np.uint8),
            point_size=END_DOT,
            point_shape="circle",
            point_shading="flat",
        )
        self.visible_sets[key] = len(points)

    def _label(self, key: str, text: str, position: np.ndarray) -> None:
        self._nodes[key] = self.server.scene.add_label(
            f"{self.root}/{key}",
            text,
            position=tuple(float(v) for v in np.asarray(position) + self.offset),
            anchor="center-left",
        )
        self.visible_sets[key] = 1

    def _clear(self, key: str) -> None:
        node = self._nodes.pop(key, None)
        if node is not None:
            node.remove()
        self.visible_sets.pop(key, None)
        self.strokes.pop(key, None)

    def _show_set(
        self,
        key: str,
        method: str,
        label: str,
        samples: np.ndarray | None,
        lift: float,
        selection=None,
    ) -> None:
        if samples is None or len(samples) == 0:
            for part in ("", "_chosen", "_candidates", "_ends", "_label"):
                self._clear(key + part)
            return
        samples = np.asarray(samples)
        colour = method_color(method)
        if selection is None:
            self._clear(key + "_candidates")
            self._lines(key, window_segments(samples), colour, SAMPLE_PX)
            self._dots(key + "_ends", samples[:, -1, :3], colour)
        else:
            kept = max(1, min(int(selection.kept), len(samples)))
            self._lines(
                key + "_candidates", window_segments(samples[kept:]), faint(colour), CANDIDATE_PX
            )
            self._lines(key, window_segments(samples[:kept]), colour, SAMPLE_PX)
            self._dots(key + "_ends", samples[:kept, -1, :3], colour)
            if key != "samples":  # the running set's executed window is drawn by show_plan
                self._lines(key + "_chosen", window_segments(samples[:1]), colour, CHOSEN_PX)
        # Beside the bundle's end, the two methods' labels `lift` apart so they never overlap.
        ends = samples[:, -1, :3]
        self._label(key + "_label", label, ends.mean(axis=0) + [0.03, 0.0, lift])

    # ---- what the view calls ------------------------------------------------------------
    def show_plan(self, plan: Plan | None, labels: dict[str, str] | None = None) -> None:
        """Draw one replan (None clears the windows, keeps the path)."""
        if plan is self._plan:
            return
        self._plan = plan
        labels = labels or {}
        with self.server.atomic():
            if plan is None:
                for key in list(self._nodes):
                    if key != "executed":
                        self._clear(key)
                return
            self._show_set(
                "samples",
                plan.method,
                labels.get(plan.method, plan.method),
                plan.samples,
                0.03,
                plan.selection,
            )
            # The window that is executed, drawn over its bundle.
            self._lines(
                "samples_chosen",
                window_segments(plan.samples[:1]),
                method_color(plan.method),
                CHOSEN_PX,
            )
            compare = plan.compare_method
            self._show_set(
                "compare",
                compare or "",
                labels.get(compare or "", compare or ""),
                plan.compare_samples if compare else None,
                -0.03,
                plan.compare_selection,
            )
            if compare is None or plan.compare_selection is None:
                self._clear("compare_chosen")
            if plan.prev_window is None:
                self._clear("previous")
            else:
                self._lines(
                    "previous", window_segments(plan.prev_window), PREVIOUS_COLOR[0], PREVIOUS_PX
                )

    def show_path(self, points: np.ndarray | None) -> None:
        """The executed tool path, (T, 3)."""
        if points is None or len(points) < 2:
            self._clear("executed")
            return
        self._lines("executed", path_segments(points), EXECUTED_COLOR[0], PATH_PX)

    def clear(self) -> None:
        self._plan = None
        for key in list(self._nodes):
            self._clear(key)
