"""The demo server: one viser server, one shared simulation, the scene and the panel.

`DemoApp` composes the parts: `Session` (the simulation thread), `MjScene` (the MuJoCo world
as viser nodes), `PlanOverlay` (the sampled windows), the duck's drag gizmo, `Panel` and
`CosineView`; `DemoView` (app/web/view.py) draws the frames the session publishes, and
`GuiGate` (app/web/guard.py) checks every value a browser sends.

Who may connect is `app.web.access`'s job (Host, Origin and token checks).
"""

from __future__ import annotations

import secrets
import threading

import numpy as np
import viser

from app.web.access import AccessGate, choose_port, gated_websockets, is_loopback
from app.web.cosine_view import CosineView
from app.web.guard import GuiGate, check_report
from app.web.panel import Panel
from app.web.policies import PolicyBook
from app.web.session import Session
from app.web.view import DemoView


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
        task: str = "drum",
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
        self.session = Session(task, policies=policies, stream_hz=stream_hz, **session_options)
        self.panel = Panel(self.server, self.session, encoder=encoder)
        self.cosine = CosineView(self.server, self.session)
        self.view = DemoView(
            self.server,
            self.panel,
            self.cosine,
            on_duck=self.session.request_duck,
            on_report=self.session.browsers.report,
        )
        self.server.on_client_disconnect(
            lambda client: self.session.browsers.forget(client.client_id)
        )
        # Every value a browser sends is checked before viser applies or rebroadcasts it.
        self.gui_gate = GuiGate(self.server, on_refused=self.panel.refused)
        self.gui_gate.check(self.view.report, check_report, broadcast=False)
        self.session.view = self.view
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

    # The drawing side (scene, overlays, cameras, the duck's gizmo) is `app/web/view.py`.

    @property
    def scene(self):
        return self.view.scene

    @property
    def overlay(self):
        return self.view.overlay

    @property
    def duck_gizmo(self):
        return self.view.duck_gizmo


def duck_position(env) -> np.ndarray | None:
    """(3,) world position of the duck body, or None if the model has none."""
    import mujoco

    body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, "duck")
    return None if body < 0 else np.array(env.data.xpos[body])
