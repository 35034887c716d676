"""The paper's Fig. 2, live: the toy cosine task and what each policy samples on it.

Two copies of the true curve y = cos(phase) are drawn one above the other: Diffusion
Policy's samples on the upper one, Diff-Control's on the lower one. The person moves a point
along the curve (the `Phase` slider, or `Play`). At that point the stateless Diffusion
Policy sees only y_t, which is passed twice per period, so its windows go both ways; the
stateful Diff-Control also sees the window it generated h steps earlier and follows the
true direction.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import viser

from app.web.frame import Plan
from app.web.overlays import PREVIOUS_COLOR, color_name, method_color, window_segments
from app.web.plot import WindowPlot
from app.web.policies import METHOD_LABELS
from app.web.sampler import clamp_denoising

#: Metres of scene per radian of phase, and per unit of y.
X_SCALE = 0.25
Y_SCALE = 0.3
#: Height of the two plots' axes.
ROWS = {"diffusion_policy": 1.1, "diff_control": 0.3}
PHASE_RANGE = (0.0, 4 * np.pi)


def curve_points(phases: np.ndarray, y: np.ndarray, row: float) -> np.ndarray:
    """(T,) phases and values -> (T, 3) scene points of a plot drawn at height `row`."""
    return np.stack([phases * X_SCALE, np.zeros_like(phases), row + y * Y_SCALE], axis=-1)


class CosineView:
    """Scene nodes and widgets of the cosine toy.

    Args:
        server: where to draw.
        session: gives the policies (`session.policies`), the sample count and denoising
            steps (`session.options`) and the worker the samples are drawn on
            (`session.sampler`: never on viser's callback threads).
    """

    def __init__(self, server: viser.ViserServer, session) -> None:
        from scenes import cosine

        self.cosine = cosine
        self.config = cosine.CosineConfig()
        self.server = server
        self.session = session
        self._lock = threading.Lock()
        self._nodes: list = []
        self._play_thread: threading.Thread | None = None
        self.last_samples: dict[str, np.ndarray] = {}
        self.last_directions: dict[str, np.ndarray] = {}
        gui = server.gui
        self.folder = gui.add_folder("Cosine toy")
        with self.folder:
            self.phase = gui.add_slider(
                "Phase", min=0.0, max=float(2 * np.pi), step=0.01, initial_value=1.2
            )
            self.phase.on_update(lambda event: self.request_samples())
            self.play = gui.add_checkbox("Play", initial_value=False)
            self.play.on_update(lambda event: self._start_play() if self.play.value else None)
            self.resample = gui.add_button("Resample")
            self.resample.on_click(lambda event: self.request_samples())
            self.summary = gui.add_markdown("")
            self.plot = WindowPlot(server)
        self.folder.visible = False

    # ---- showing and hiding -------------------------------------------------------------
    def show(self) -> None:
        self.folder.visible = True
        server = self.server
        phases = np.linspace(*PHASE_RANGE, 400)
        y = self.cosine.curve(phases)
        for method, row in ROWS.items():
            pts = curve_points(phases, y, row)
            self._nodes.append(
                server.scene.add_line_segments(
                    f"/cosine/{method}/curve",
                    points=np.stack([pts[:-1], pts[1:]], axis=1),
                    colors=(60, 60, 60),
                    thickness=0.006,
                )
            )
            self._nodes.append(
                server.scene.add_label(
                    f"/cosine/{method}/label",
                    f"{METHOD_LABELS[method]} ({color_name(method)})",
                    position=(PHASE_RANGE[0] * X_SCALE, 0.0, row + 1.45 * Y_SCALE),
                    anchor="bottom-left",
                )
            )
        # Centred a little right of the curves: the panel covers the right of the page.
        eye, target = (2.0, -2.7, 0.72), (2.0, 0.0, 0.72)
        server.initial_camera.position = eye
        server.initial_camera.look_at = target
        for client in server.get_clients().values():
            client.camera.position = eye
            client.camera.look_at = target
        self.request_samples()

    def hide(self) -> None:
        self.play.value = False
        self.folder.visible = False
        for node in self._nodes:
            node.remove()
        self._nodes.clear()
        for method in ROWS:
            for part in ("samples", "previous", "point"):
                self.server.scene.remove_by_name(f"/cosine/{method}/{part}")

    # ---- sampling -----------------------------------------------------------------------
    def request_samples(self) -> None:
        """Sample and draw at the slider's phase, on the session's sampler thread (the
        newest request wins: a fast-moving slider skips phases, never queues them)."""
        self.session.sampler.submit("cosine", self.draw_samples)

    def draw_samples(self) -> dict[str, str]:
        """Sample both policies at the slider's phase and draw them.

        Returns:
            {method: reason} for the policies that could not be drawn.
        """
        phase = float(self.phase.value)
        y_now = float(self.cosine.curve(phase))
        n = int(self.session.options.num_samples)
        available = self.session.policies.available("cosine")
        missing: dict[str, str] = {}
        lines = []
        with self._lock:
            for method, row in ROWS.items():
                self._draw_point(method, phase, y_now, row)
                why = available.get(method)
                if why is not None:
                    missing[method] = why
                    lines.append(f"- {METHOD_LABELS[method]}: unavailable ({why})")
                    continue
                try:
                    samples = self._sample(method, phase, y_now, n)
                except Exception as exc:
                    missing[method] = str(exc)
                    lines.append(f"- {METHOD_LABELS[method]}: failed ({exc})")
                    continue
                self.last_samples[method] = samples
                dirs = self.cosine.direction(samples, y_now)
                self.last_directions[method] = dirs
                truth = self.cosine.true_direction(phase)
                right = int((dirs == truth).sum())
                lines.append(f"- {METHOD_LABELS[method]}: {right} of {n} windows go the true way")
                x = phase + self.cosine.PHASE_STEP * (np.arange(samples.shape[1]) + 1)
                windows = np.stack([curve_points(x, s[:, 0], row) for s in samples])
                self.server.scene.add_line_segments(
                    f"/cosine/{method}/samples",
                    points=window_segments(windows),
                    colors=method_color(method),
                    thickness=0.005,
                )
                if method == "diff_control":
                    prev = self.cosine.previous_window(phase, self.config)
                    xp = phase + self.cosine.PHASE_STEP * (
                        np.arange(len(prev)) + 1 - self.config.execution_horizon
                    )
                    self.server.scene.add_line_segments(
                        f"/cosine/{method}/previous",
                        points=window_segments(curve_points(xp, prev[:, 0], row)[None]),
                        colors=PREVIOUS_COLOR[0],
                        thickness=0.009,
                    )
        self.summary.content = f"At phase {phase:.2f} (y = {y_now:.2f}):\n" + "\n".join(lines)
        drawn = {m: s for m, s in self.last_samples.items() if m not in missing}
        if "diff_control" in drawn:
            self.plot.show(
                "cosine",
                Plan(
                    method="diff_control",
                    samples=drawn["diff_control"],
                    compare_method="diffusion_policy" if "diffusion_policy" in drawn else None,
                    compare_samples=drawn.get("diffusion_policy"),
                ),
                METHOD_LABELS,
            )
        return missing

    def _sample(self, method: str, phase: float, y_now: float, n: int) -> np.ndarray:
        executor = self.session.policies.executor("cosine", method)
        steps = clamp_denoising(executor.policy, self.session.options.denoising_steps)
        obs = {"state": np.array([y_now], dtype=np.float32)}
        # The true history: the window a policy following the curve made h steps ago.
        prev = (
            self.cosine.previous_window(phase, self.config)
            if executor.policy.uses_history
            else None
        )
        return executor.sample(obs, n, prev_window=prev, denoising_steps=steps)

    def _draw_point(self, method: str, phase: float, y_now: float, row: float) -> None:
        self.server.scene.add_icosphere(
            f"/cosine/{method}/point",
            radius=0.03,
            color=(220, 30, 30),
            position=tuple(curve_points(np.array([phase]), np.array([y_now]), row)[0]),
        )

    def _start_play(self) -> None:
        if self._play_thread is not None and self._play_thread.is_alive():
            return

        def play() -> None:
            # The point advances in real time (one step per 0.1 s, like the robot tasks);
            # a redraw takes a sampling call per policy, so it keeps up as it can.
            while self.play.value and self.folder.visible:
                start = time.monotonic()
                phase = (float(self.phase.value) + self.cosine.PHASE_STEP) % (2 * np.pi)
                self.phase.value = phase  # requests the samples at the new phase
                time.sleep(max(0.0, 0.1 - (time.monotonic() - start)))

        self._play_thread = threading.Thread(target=play, name="cosine-play", daemon=True)
        self._play_thread.start()
