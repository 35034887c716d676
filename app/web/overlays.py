"""The policies' plans drawn in the scene as end-effector paths.

At each replanning step: the N windows the running policy sampled, with `Compare` the other
policy's windows from the same observation, the window generated h steps earlier (the
condition of Diff-Control's transition model) and the path the end effector has executed.
Each set is one line-segment node, so a replan costs a handful of messages.
"""

from __future__ import annotations

import numpy as np
import viser

#: RGB per method, and the name of the colour the panel's legend uses.
METHOD_COLORS: dict[str, tuple[tuple[int, int, int], str]] = {
    # Lines are drawn unlit and come out lighter than these values: keep them saturated.
    "diff_control": ((0, 50, 220), "blue"),
    "diffusion_policy": ((235, 75, 0), "orange"),
    "image_bc": ((0, 140, 40), "green"),
    "modattn": ((120, 20, 170), "purple"),
    "bcz_lstm": ((0, 130, 130), "teal"),
    "expert": ((90, 90, 90), "grey"),
}
EXECUTED_COLOR = ((20, 20, 20), "black")
PREVIOUS_COLOR = ((220, 0, 120), "pink")


def method_color(method: str) -> tuple[int, int, int]:
    return METHOD_COLORS.get(method, ((120, 120, 120), "grey"))[0]


def color_name(method: str) -> str:
    return METHOD_COLORS.get(method, ((120, 120, 120), "grey"))[1]


def window_segments(windows: np.ndarray) -> np.ndarray:
    """(N, W, >=3) windows of end-effector poses -> (N * (W - 1), 2, 3) line segments."""
    xyz = np.asarray(windows, dtype=np.float32)[..., :3]
    if xyz.ndim == 2:
        xyz = xyz[None]
    return np.stack([xyz[:, :-1], xyz[:, 1:]], axis=2).reshape(-1, 2, 3)


def path_segments(points: np.ndarray) -> np.ndarray:
    """(T, 3) path -> (T - 1, 2, 3) segments."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return np.stack([points[:-1], points[1:]], axis=1)


class PlanOverlay:
    """Line-segment nodes for the sampled windows, the previous window and the executed path.

    Args:
        server: where to draw.
        root: scene-tree prefix of the nodes.
        thickness: line width in metres.
    """

    def __init__(
        self, server: viser.ViserServer, root: str = "/plans", thickness: float = 0.003
    ) -> None:
        self.server = server
        self.root = root
        self.thickness = thickness
        self._nodes: dict[str, viser.SceneNodeHandle] = {}
        self.visible_sets: dict[str, int] = {}

    def _lines(
        self, key: str, segments: np.ndarray, color: tuple[int, int, int], thickness: float
    ) -> None:
        if len(segments) == 0:
            self._clear(key)
            return
        # Same name replaces the node in every browser: one message per set.
        self._nodes[key] = self.server.scene.add_line_segments(
            f"{self.root}/{key}",
            points=segments,
            colors=np.broadcast_to(np.array(color, dtype=np.uint8), segments.shape).copy(),
            thickness=thickness,
        )
        self.visible_sets[key] = len(segments)

    def _clear(self, key: str) -> None:
        node = self._nodes.pop(key, None)
        if node is not None:
            node.remove()
        self.visible_sets.pop(key, None)

    def show_plan(
        self,
        method: str,
        samples: np.ndarray | None,
        compare_method: str | None = None,
        compare_samples: np.ndarray | None = None,
        prev_window: np.ndarray | None = None,
    ) -> None:
        """Draw one replan. samples, compare_samples: (N, W, A); prev_window: (W, A)."""
        with self.server.atomic():
            if samples is None:
                self._clear("samples")
            else:
                self._lines(
                    "samples", window_segments(samples), method_color(method), self.thickness
                )
            if compare_samples is None or compare_method is None:
                self._clear("compare")
            else:
                self._lines(
                    "compare",
                    window_segments(compare_samples),
                    method_color(compare_method),
                    self.thickness,
                )
            if prev_window is None:
                self._clear("previous")
            else:
                self._lines(
                    "previous",
                    window_segments(prev_window),
                    PREVIOUS_COLOR[0],
                    self.thickness * 1.6,
                )

    def show_path(self, points: np.ndarray) -> None:
        """The executed end-effector path, (T, 3)."""
        if len(points) < 2:
            self._clear("executed")
            return
        self._lines("executed", path_segments(points), EXECUTED_COLOR[0], self.thickness * 1.3)

    def clear(self) -> None:
        for key in list(self._nodes):
            self._clear(key)
