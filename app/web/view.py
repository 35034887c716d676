"""The drawing side of the demo: it draws the frames the simulation publishes, nothing else.

`DemoView` implements the session's `View`: `world_changed` (a new task's MjModel: the scene
is rebuilt) and `draw` (one `Frame`: body poses, the duck's gizmo, the executed path, the
replan's windows, the panel). It never reads the environment or the session's state. It
also owns the camera presets of the `View` dropdown (every tab, and tabs opened later, look
where it says) and the little report every page sends about how fast it draws.
"""

from __future__ import annotations

import threading

import numpy as np
import viser
from viser import _messages

from app.web.frame import Frame
from app.web.mjviser import MjScene
from app.web.overlays import PREVIOUS_COLOR, PlanOverlay, color_name, selection_legend
from app.web.panel import VIEWS, Panel
from app.web.policies import METHOD_LABELS
from app.web.streaming import BROWSER_REPORT_JS, FRAME_MARKER_ID, frame_marker_html

#: The occluder board: opaque to the robot's camera (the model's alpha), see-through here.
SEE_THROUGH = {"occluder_board": 0.25}
#: How far towards the viewer the overlays are drawn, so the tool does not hide them (m).
OVERLAY_TOWARDS_VIEWER = 0.06


def camera_preset(view: str, workspace: np.ndarray, target: np.ndarray) -> tuple:
    """(position, look_at) of the `View` preset for a task whose target is at `target`."""
    if view == VIEWS[0]:  # close-up from the side, the target left of the page's centre
        look_at = np.asarray(target, dtype=float) + np.array([0.0, 0.0, 0.08])
        position = look_at + np.array([0.12, -0.62, 0.14])
    else:  # the whole workspace, low over the table
        look_at = np.asarray(workspace, dtype=float).mean(axis=0) * np.array([1.0, 1.0, 0.5])
        position = look_at + np.array([0.6, -0.85, 0.5])
    # Aim a little right of the task: the panel covers the right of the page.
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    shift = 0.2 if view == VIEWS[0] else 0.12
    look_at = look_at + shift * right / np.linalg.norm(right)
    return position, look_at


class DemoView:
    """Scene, overlays and panel of one server.

    Args:
        server: the viser server.
        panel: the robot tasks' panel.
        cosine: the cosine toy's view.
        on_duck: `on_duck(xyz, final) -> Future | None`, the duck gizmo's drags.
        on_report: `on_report(client_id, text)`, a page's drawing report.
    """

    def __init__(self, server: viser.ViserServer, panel: Panel, cosine, on_duck, on_report) -> None:
        self.server = server
        self.panel = panel
        self.cosine = cosine
        self._on_duck = on_duck
        self.scene: MjScene | None = None
        self.overlay = PlanOverlay(server)
        self.duck_gizmo: viser.TransformControlsHandle | None = None
        self._dragging = False
        self._task: str | None = None
        self._workspace: np.ndarray | None = None
        self._target: np.ndarray | None = None
        self._path_key: tuple | None = None
        self._aimed: tuple | None = None
        self._lock = threading.Lock()
        self.frames_drawn = 0
        self.last_frame: Frame | None = None
        self._legend_plan = None

        gui = server.gui
        # Every page reports how fast it draws into this hidden widget (see streaming.py).
        self.report = gui.add_text("Browser report", initial_value="", visible=False)
        self.report.on_update(lambda event: on_report(event.client_id, self.report.value))
        self.marker = gui.add_html(frame_marker_html(0))
        # Sent once; viser replays it to every page that connects later.
        server._websock_server.queue_message(  # viser has no public call for a page script
            _messages.RunJavascriptMessage(
                source=BROWSER_REPORT_JS
                % {"uuid": self.report._impl.uuid, "marker": FRAME_MARKER_ID}
            )
        )
        panel.view.on_update(lambda event: self.apply_view())
        server.on_client_connect(lambda client: self._point(client))

    # ---- the session's View protocol (called on the simulation thread) ------------------
    def world_changed(self, task: str, model) -> None:
        with self._lock:
            if self.scene is not None:
                self.scene.remove()
                self.scene = None
            if self.duck_gizmo is not None:
                self.duck_gizmo.remove()
                self.duck_gizmo = None
            self.overlay.clear()
            self.cosine.hide()
            self._task = task
            self._target = None
            self._path_key = None
            if model is not None:
                self.scene = MjScene(self.server, model, opacity=SEE_THROUGH)
        self.panel.task_changed(task)
        if model is None and task == "cosine":
            self.cosine.show()

    def draw(self, frame: Frame) -> None:
        with self._lock:
            if frame.task != self._task:
                return
            if self.scene is not None and frame.xpos is not None:
                self.scene.update_poses(frame.xpos, frame.xquat)
            if frame.workspace is not None and frame.target is not None:
                # Aim at the task when it appears and at each new episode (a drag does not
                # move the cameras).
                if (frame.world, frame.episode) != self._aimed:
                    self._aimed = (frame.world, frame.episode)
                    self._workspace, self._target = frame.workspace, np.array(frame.target)
                    self.apply_view()
            if frame.duck_pos is not None:
                if self.duck_gizmo is None:
                    self._add_duck_gizmo(frame.duck_pos)
                elif not self._dragging:
                    self.duck_gizmo.position = frame.duck_pos
            path = frame.path
            key = None if path is None or not len(path) else (len(path), tuple(path[-1]))
            if key != self._path_key:
                self._path_key = key
                self.overlay.show_path(path)
            self.overlay.show_plan(frame.plan, METHOD_LABELS)
            self.panel.draw(frame)
            if frame.plan is not self._legend_plan:
                self._legend_plan = frame.plan
                self._show_selection_legend(frame.plan)
            self.marker.content = frame_marker_html(frame.seq)
            self.frames_drawn += 1
            self.last_frame = frame

    def _show_selection_legend(self, plan) -> None:
        """In the panel's legend, a set drawn with a `Selection` (BID's candidates) gets one
        line per stroke drawn (see `overlays.selection_legend`) instead of the plain one, and
        the previous window's line says that it is what the kept ones are closest to."""
        if plan is None or (plan.selection is None and plan.compare_selection is None):
            return
        sets = [(plan.method, plan.samples, plan.selection, False)]
        if plan.compare_method is not None and plan.compare_samples is not None:
            sets.append((plan.compare_method, plan.compare_samples, plan.compare_selection, True))
        lines = self.panel.legend.content.split("\n")
        for method, samples, selection, compare in sets:
            if selection is None:
                continue
            label = METHOD_LABELS.get(method, method)
            ours = [
                f"- {line}"
                for line in selection_legend(method, label, len(samples), selection, compare)
            ]
            plain = f"- {color_name(method)}: {label}'s "
            at = next((i for i, line in enumerate(lines) if line.startswith(plain)), None)
            if at is None:
                lines[int(compare) : int(compare)] = ours
            else:
                lines[at : at + 1] = ours
            previous = f"- {PREVIOUS_COLOR[1]}: the previous window"
            if plan.prev_window is not None and selection.kept < len(samples):
                lines = [
                    f"{previous} (Diff-Control's condition; {label} kept the candidates "
                    "closest to it)"
                    if line.startswith(previous)
                    else line
                    for line in lines
                ]
        self.panel.legend.content = "\n".join(line for line in lines if line)

    def backlog(self) -> int:
        """Messages the slowest connected page has not yet been sent (0 if it cannot be
        told: viser keeps the count in its broadcast buffer, which has no public reader)."""
        try:
            buffer = self.server._websock_server._broadcast_buffer
            cursors = list(buffer.generator_cursors.values())
            return int(buffer.message_counter - min(cursors)) if cursors else 0
        except Exception:
            return 0

    # ---- cameras ------------------------------------------------------------------------
    def apply_view(self) -> None:
        """Point every tab's camera (and new tabs') as the `View` dropdown says."""
        if self._workspace is None or self._target is None:
            return
        position, look_at = camera_preset(self.panel.view.value, self._workspace, self._target)
        towards = position - look_at
        self.overlay.set_offset(OVERLAY_TOWARDS_VIEWER * towards / np.linalg.norm(towards))
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        for client in self.server.get_clients().values():
            self._point(client)

    def _point(self, client) -> None:
        if self._workspace is None or self._target is None:
            return
        position, look_at = camera_preset(self.panel.view.value, self._workspace, self._target)
        client.camera.position = position
        client.camera.look_at = look_at

    # ---- the duck's gizmo ---------------------------------------------------------------
    def _add_duck_gizmo(self, position: np.ndarray) -> None:
        # Arrows only (no plane squares), small: it sits on the duck, under the windows.
        self.duck_gizmo = self.server.scene.add_transform_controls(
            "/duck_gizmo",
            scale=0.09,
            disable_rotations=True,
            disable_sliders=True,
            depth_test=False,
            position=tuple(float(v) for v in position),
        )

        @self.duck_gizmo.on_update
        def _(event) -> None:
            # "start"/"update" while the person drags, "end" at release.
            self._dragging = event.phase != "end"
            future = self._on_duck(np.array(event.target.position), event.phase == "end")
            if future is not None:
                try:
                    future.result(10)
                except Exception as exc:
                    self.panel.feedback.content = f"Moving the duck failed: {exc}"
