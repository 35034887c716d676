"""The demo server: one viser server, one shared simulation, the scene and the panel.

`DemoApp` composes the parts: `Session` (the simulation thread), `MjScene` (the MuJoCo world
as viser nodes), `PlanOverlay` (the sampled windows), the duck's drag gizmo, `Panel` and
`CosineView`. It implements the session's `View` protocol: the session calls `task_changed`,
`frame` and `plan` from its thread, with the session's lock held.

Who may connect is `app.web.access`'s job (Host, Origin and token checks).
"""

from __future__ import annotations

import secrets
import threading

import numpy as np
import viser

from app.web.access import AccessGate, choose_port, gated_websockets, is_loopback
from app.web.cosine_view import CosineView
from app.web.mjviser import MjScene
from app.web.overlays import PlanOverlay
from app.web.panel import VIEWS, Panel
from app.web.policies import PolicyBook
from app.web.session import Plan, Session


class DemoApp:
    """The running web app.

    Args:
        task: the first task shown ("duck", "drum" or "cosine").
        host: interface to bind (127.0.0.1 keeps the demo on this machine). Any other
            host requires an access token on every request (see `AccessGate`).
        port: port to try first; the next free one is taken if it is busy. 0 lets the
            operating system choose.
        token: the access token for a non-loopback host (made at random when None).
        stream_hz: most frames per second sent to browsers (0 pauses streaming).
        policies, encoder, session_options: test hooks (fake policies, a fake encoder,
            `make_env`/`expert` for `Session`).
    """

    def __init__(
        self,
        task: str = "duck",
        host: str = "127.0.0.1",
        port: int = 8080,
        stream_hz: float = 10.0,
        policies: PolicyBook | None = None,
        encoder=None,
        token: str | None = None,
        **session_options,
    ) -> None:
        self.requested_port = port
        port = choose_port(host, port)
        if not is_loopback(host) and token is None:
            token = secrets.token_urlsafe(16)
        self.token = None if is_loopback(host) else token
        self.gate = AccessGate(host, lambda: self.server.get_port(), self.token)
        with gated_websockets(self.gate):
            self.server = viser.ViserServer(
                host=host, port=port, label="Diff-Control demo", verbose=False
            )
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large")
        self.session = Session(
            task, policies=policies, view=self, stream_hz=stream_hz, **session_options
        )
        self.scene: MjScene | None = None
        self.overlay = PlanOverlay(self.server)
        self.duck_gizmo: viser.TransformControlsHandle | None = None
        self._dragging = False
        self._last_path_len = -1
        self.panel = Panel(self.server, self.session, encoder=encoder)
        self.panel.view.on_update(lambda event: self.session.submit(self._apply_view))
        self.cosine = CosineView(self.server, self.session)
        if encoder is None:
            # Load the sentence encoder while the page opens, not at the first Run.
            threading.Thread(target=self._warm_encoder, daemon=True).start()
        self.session.start()

    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The address to open (with the access token on a non-loopback host)."""
        host = self.host
        if ":" in host:
            host = f"[{host}]"
        token = f"/?token={self.token}" if self.token else ""
        return f"http://{host}:{self.port}{token}"

    def stop(self) -> None:
        self.session.stop()
        self.server.stop()

    def _warm_encoder(self) -> None:
        try:
            self.panel.encoder().encode(["warm up"])
        except Exception as exc:  # shown when Run is pressed
            print(f"diffcontrol demo: the language encoder could not be loaded: {exc}")

    # ---- View protocol (called on the simulation thread) --------------------------------
    def task_changed(self, session: Session) -> None:
        if self.scene is not None:
            self.scene.remove()
            self.scene = None
        if self.duck_gizmo is not None:
            self.duck_gizmo.remove()
            self.duck_gizmo = None
        self.overlay.clear()
        self.cosine.hide()
        env = session.unwrapped
        if session.task == "cosine":
            self.cosine.show()
        elif env is not None:
            self.scene = MjScene(self.server, env.model)
            self._set_camera(env)
            self.panel.view.value = VIEWS[0]
            if hasattr(env, "move_duck"):
                self._add_duck_gizmo(session)
        self._last_path_len = -1
        self.panel.task_changed()
        self.frame(session)

    def frame(self, session: Session) -> None:
        env = session.unwrapped
        if self.scene is not None and env is not None:
            self.scene.update(env.data)
            if self.duck_gizmo is not None and not self._dragging:
                pos = duck_position(env)
                if pos is not None:
                    self.duck_gizmo.position = pos
            if len(session.path) != self._last_path_len:
                self._last_path_len = len(session.path)
                self.overlay.show_path(np.array(session.path[-300:]))
        self.panel.update_readouts(session.readouts())
        if session.obs is not None:
            self.panel.update_camera(session.obs.get("image"))

    def plan(self, session: Session, plan: Plan | None) -> None:
        if plan is None:
            self.overlay.clear()
            self._last_path_len = -1
            return
        self.overlay.show_plan(
            plan.method, plan.samples, plan.compare_method, plan.compare_samples, plan.prev_window
        )

    # ---- scene helpers ------------------------------------------------------------------
    def _apply_view(self) -> None:
        """Point every tab's camera as the `View` dropdown says (on the simulation thread)."""
        env = self.session.unwrapped
        if env is None:
            return
        if self.panel.view.value == VIEWS[0]:
            self._set_camera(env)
            return
        target = np.asarray(self.session.info.get("target_pos", env.model.stat.center), dtype=float)
        look_at = target + np.array([0.0, 0.0, 0.1])
        position = look_at + np.array([0.15, -0.55, 0.12])
        for client in self.server.get_clients().values():
            client.camera.position = position
            client.camera.look_at = look_at

    def _set_camera(self, env) -> None:
        workspace = getattr(env, "workspace", None)
        if workspace is not None:
            # The task happens in the arm's workspace box, low over the table.
            center = np.asarray(workspace, dtype=float).mean(axis=0) * np.array([1.0, 1.0, 0.5])
            position = center + np.array([0.6, -0.85, 0.5])
            # Aim a little right of the task: the panel covers the right of the page.
            forward = (center - position) / np.linalg.norm(center - position)
            right = np.cross(forward, [0.0, 0.0, 1.0])
            center = center + 0.12 * right / np.linalg.norm(right)
        else:
            center = np.array(env.model.stat.center, dtype=float)
            position = center + float(env.model.stat.extent) * np.array([0.9, -0.9, 0.6])
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = center
        for client in self.server.get_clients().values():
            client.camera.position = position
            client.camera.look_at = center

    def _add_duck_gizmo(self, session: Session) -> None:
        env = session.unwrapped
        pos = duck_position(env)
        self.duck_gizmo = self.server.scene.add_transform_controls(
            "/duck_gizmo",
            scale=0.12,
            disable_rotations=True,
            depth_test=False,
            position=pos if pos is not None else (0.0, 0.0, 0.0),
        )

        @self.duck_gizmo.on_update
        def _(event) -> None:
            # "start"/"update" while the person drags, "end" at release.
            self._dragging = event.phase != "end"
            future = session.request_duck(
                np.array(event.target.position), final=event.phase == "end"
            )
            if future is not None:
                try:
                    future.result(10)
                except Exception as exc:
                    self.panel.message.content = f"Moving the duck failed: {exc}"


def duck_position(env) -> np.ndarray | None:
    """(3,) world position of the duck body, or None if the model has none."""
    import mujoco

    body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, "duck")
    return None if body < 0 else np.array(env.data.xpos[body])
