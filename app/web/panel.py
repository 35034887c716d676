"""The control panel: what a person sets and reads, in the order it appears on the page.

Widgets are made in order and wired to the shared `Session` next to where they are made.
Callbacks run on viser's thread pool; they never touch the simulation directly but submit
commands to it. Labels here are what the tests and the docs refer to.
"""

from __future__ import annotations

import re
import threading

import numpy as np
import viser

from app.web.instructions import check_instruction
from app.web.overlays import EXECUTED_COLOR, PREVIOUS_COLOR, color_name
from app.web.policies import LABEL_METHODS, METHOD_LABELS, compare_partner
from app.web.session import LABEL_TASKS, TASK_LABELS, Readouts, Session

_UNAVAILABLE = " (unavailable)"
#: Camera presets: the whole scene, or the task from the side, where the windows' up and
#: down (the drum's strike or lift) are easiest to tell apart.
VIEWS = ("Overview", "Close-up (side)")


def _trained_instructions(task: str) -> tuple[str, ...]:
    from scenes.config import task_config

    return tuple(task_config(task).instructions)


def _default_encoder():
    from policy.language import get_text_encoder

    return get_text_encoder()


class Panel:
    """The GUI of one server (shared by every tab).

    Args:
        server: the viser server.
        session: the simulation the widgets drive.
        encoder: sentence encoder for instructions (`encode(list[str]) -> (N, L)`).
        instructions: `instructions(task) -> tuple[str, ...]`, the trained paraphrases.
    """

    def __init__(
        self, server: viser.ViserServer, session: Session, encoder=None, instructions=None
    ) -> None:
        self.server = server
        self.session = session
        self._encoder = encoder
        self._instructions = instructions or _trained_instructions
        self._image_key: tuple | None = None
        self._syncing = threading.local()
        gui = server.gui

        self.task = gui.add_dropdown(
            "Task", options=tuple(TASK_LABELS.values()), initial_value=TASK_LABELS[session.task]
        )

        @self.task.on_update
        def _(event: viser.GuiEvent) -> None:
            if self._is_syncing():
                return
            self.feedback.content = f"Loading {self.task.value} ..."
            session.request_task(LABEL_TASKS[self.task.value])

        self.instruction = gui.add_text("Instruction", initial_value="")
        self.run = gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY)
        self.run.on_click(lambda event: self.on_run())
        self.feedback = gui.add_markdown("")

        self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)

        @self.pause.on_click
        def _(event: viser.GuiEvent) -> None:
            session.request_pause(self.pause.label == "Pause").result(10)
            self.update_readouts(session.readouts())

        self.reset = gui.add_button("Reset", icon=viser.Icon.REFRESH)

        @self.reset.on_click
        def _(event: viser.GuiEvent) -> None:
            session.request_reset().result(30)
            self.instruction.value = getattr(session.unwrapped, "instruction", "") or ""
            self.feedback.content = "Reset: a new episode."

        # Where every tab's camera looks; the server wires it (it knows the scene).
        self.view = gui.add_dropdown("View", options=VIEWS, initial_value=VIEWS[0])

        self.readouts = gui.add_folder("Readouts")
        with self.readouts:
            self.status = gui.add_text("Status", initial_value="idle", disabled=True)
            self.hits = gui.add_text("Hits", initial_value="0", disabled=True)
            self.duck_height = gui.add_text("Duck height (cm)", initial_value="", disabled=True)
            self.elapsed = gui.add_text("Elapsed time (s)", initial_value="0.0", disabled=True)
            self.gap = gui.add_text("Execution gap (cm)", initial_value="", disabled=True)
            self.latency = gui.add_text("Policy latency (ms)", initial_value="", disabled=True)
            self.stream = gui.add_text("Stream / real time", initial_value="", disabled=True)
        self.message = gui.add_markdown("")

        with gui.add_folder("Policy"):
            self.policy = gui.add_dropdown("Policy", options=("Expert",), initial_value="Expert")

            @self.policy.on_update
            def _(event: viser.GuiEvent) -> None:
                if self._is_syncing():
                    return
                self.on_policy(self.policy.value)

            self.availability = gui.add_markdown("")
            self.compare = gui.add_checkbox("Compare", initial_value=False)

            @self.compare.on_update
            def _(event: viser.GuiEvent) -> None:
                session.set_options(compare=bool(self.compare.value))
                self._show_legend()

            self.samples = gui.add_slider(
                "Samples", min=1, max=32, step=1, initial_value=session.num_samples
            )
            self.samples.on_update(
                lambda event: session.set_options(num_samples=int(self.samples.value))
            )
            # Until it is moved, each policy uses its own configured number of steps.
            self.denoising = gui.add_slider(
                "Denoising steps", min=1, max=100, step=1, initial_value=10
            )
            self.denoising.on_update(
                lambda event: session.set_options(denoising_steps=int(self.denoising.value))
            )
            self.legend = gui.add_markdown("")

        self.occlude = gui.add_checkbox("Occlude camera", initial_value=False)

        @self.occlude.on_update
        def _(event: viser.GuiEvent) -> None:
            if self._is_syncing():
                return
            try:
                session.request_occluded(bool(self.occlude.value)).result(10)
            except Exception as exc:
                self.feedback.content = f"Occlude camera: {exc}"

        self.camera = gui.add_image(
            np.zeros((96, 96, 3), np.uint8), label="Robot camera", format="png"
        )

        self.task_changed()

    # ---- callbacks ----------------------------------------------------------------------
    def encoder(self):
        if self._encoder is None:
            self._encoder = _default_encoder()
        return self._encoder

    def on_run(self) -> bool:
        """Check the instruction; start the selected policy if it passes. Returns whether a
        run was started."""
        session = self.session
        task = session.task
        if task == "cosine":
            self.feedback.content = "The cosine toy has no instruction: move the **Phase** slider."
            return False
        try:
            check = check_instruction(
                self.instruction.value, self._instructions(task), self.encoder()
            )
        except Exception as exc:  # the encoder could not load: say so, keep the server up
            self.feedback.content = f"The instruction could not be embedded: {exc}"
            return False
        self.feedback.content = check.message
        if not check.ok:
            return False
        method = LABEL_METHODS[self.policy.value.removesuffix(_UNAVAILABLE)]
        try:
            session.request_run(method, self.instruction.value.strip(), check.embedding).result(60)
        except Exception as exc:
            self.feedback.content = f"{check.message}\n\nCould not start: {exc}"
            return False
        self.update_readouts(session.readouts())
        return True

    def on_policy(self, label: str) -> None:
        method = LABEL_METHODS[label.removesuffix(_UNAVAILABLE)]
        why = self.session.policies.available(self.session.task).get(method)
        if why is not None:
            self.feedback.content = f"{METHOD_LABELS[method]} is unavailable: {why}."
            with self._sync():
                self.policy.value = self._method_label(self.session.method)
            return
        self.session.set_options(method=method)
        self._show_legend()

    # ---- updates from the session -------------------------------------------------------
    def task_changed(self) -> None:
        """Refill the task-dependent widgets (policies, visibility, instruction)."""
        session = self.session
        task = session.task
        available = session.policies.available(task)
        with self._sync():
            self.task.value = TASK_LABELS[task]
            options = [self._method_label(m, available) for m in METHOD_LABELS]
            if task == "cosine":
                options = [o for o in options if not o.startswith("Expert")]
            self.policy.options = tuple(options)
            self.policy.value = self._method_label(session.method, available)
            self.occlude.value = bool(getattr(session.unwrapped, "occluded", False))
        by_reason: dict[str, list[str]] = {}
        for m, why in available.items():
            if why is not None and not (task == "cosine" and m == "expert"):
                # "no checkpoint for duck (expected /path/...)": the path is for the docs.
                short = re.sub(r"\s*\(expected [^)]*\)", "", why)
                by_reason.setdefault(short, []).append(METHOD_LABELS[m])
        self.availability.content = "\n".join(
            f"Unavailable: {', '.join(names)} ({why})." for why, names in by_reason.items()
        )
        robot = task != "cosine"
        for handle in (
            self.readouts,
            self.view,
            self.instruction,
            self.run,
            self.pause,
            self.reset,
            self.occlude,
            self.camera,
            self.policy,
            self.compare,
        ):
            handle.visible = robot
        self.hits.visible = task == "drum"
        self.duck_height.visible = task == "duck"
        self.instruction.value = getattr(session.unwrapped, "instruction", "") or ""
        self.feedback.content = (
            f"**{TASK_LABELS[task]}**: type an instruction and press **Run**." if robot else ""
        )
        self._image_key = None
        self._show_legend()

    def update_readouts(self, r: Readouts) -> None:
        self.status.value = r.status
        if r.hits is not None:
            self.hits.value = str(r.hits)
        self.duck_height.value = "" if r.duck_height is None else f"{100 * r.duck_height:.1f}"
        self.elapsed.value = f"{r.elapsed:.1f}"
        self.gap.value = "" if r.execution_gap_cm is None else f"{r.execution_gap_cm:.2f}"
        self.latency.value = "" if r.latency_ms is None else f"{r.latency_ms:.0f}"
        rtf = "" if r.realtime_factor is None else f", {r.realtime_factor:.2f}x real time"
        self.stream.value = ("paused" if r.stream_hz <= 0 else f"{r.stream_hz:.1f} Hz") + rtf
        paused = r.status == "paused"
        if self.pause.label != ("Resume" if paused else "Pause"):
            self.pause.label = "Resume" if paused else "Pause"
            self.pause.icon = viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE
        self.message.content = r.message

    def update_camera(self, image: np.ndarray | None) -> None:
        """Show the policy's camera frame (H, W, 3) uint8 if it changed."""
        if image is None:
            return
        key = (image.shape, hash(image.tobytes()))
        if key != self._image_key:
            self._image_key = key
            # Nearest-neighbour enlargement: the same pixels the policy sees, big enough to read.
            scale = max(1, 192 // max(image.shape[:2]))
            self.camera.image = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)

    # ---- helpers ------------------------------------------------------------------------
    def _method_label(self, method: str, available: dict | None = None) -> str:
        if available is None:
            available = self.session.policies.available(self.session.task)
        label = METHOD_LABELS[method]
        return label if available.get(method) is None else label + _UNAVAILABLE

    def _show_legend(self) -> None:
        method = self.session.method
        if method == "expert":
            lines = ["Expert: the scripted demonstrator (no sampled windows)"]
        else:
            lines = [f"{color_name(method)}: {METHOD_LABELS[method]}'s sampled windows"]
        if self.compare.value and self.session.task != "cosine":
            other = compare_partner(method)
            lines.append(f"{color_name(other)}: {METHOD_LABELS[other]}'s windows (Compare)")
        if self.session.task == "cosine":
            lines = [
                f"{color_name('diffusion_policy')}: Diffusion Policy's windows (upper curve)",
                f"{color_name('diff_control')}: Diff-Control's windows (lower curve)",
            ]
        lines.append(f"{PREVIOUS_COLOR[1]}: the previous window (Diff-Control's condition)")
        if self.session.task != "cosine":
            lines.append(f"{EXECUTED_COLOR[1]}: the executed end-effector path")
        self.legend.content = "\n".join(f"- {line}" for line in lines)

    def _is_syncing(self) -> bool:
        return getattr(self._syncing, "on", False)

    def _sync(self):
        panel = self

        class _Guard:
            def __enter__(self):
                panel._syncing.on = True

            def __exit__(self, *exc):
                panel._syncing.on = False

        return _Guard()
