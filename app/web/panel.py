"""The robot tasks' control panel: what a person sets and reads, in the order it appears.

The page opens ready to make its point: Diff-Control selected with Compare (Diffusion
Policy) on, the task's first instruction typed in, a close-up view of the task; one click on
Run shows both methods' sampled windows, in the scene and in the live plot. The first screen
holds what a run is watched with (the buttons, the robot camera, the plot and how far apart
each method's samples are, the legend); the readouts and the policy settings follow.

Widgets are made in order and wired next to where they are made. Callbacks run on viser's
thread pool and only submit commands to the `Session`; what the panel shows comes from the
frames the session publishes (`draw`). Labels here are what the tests and the docs refer to.
"""

from __future__ import annotations

import re
import threading

import numpy as np
import viser

from app.instructions import grounding
from app.web.frame import Frame, Plan
from app.web.overlays import EXECUTED_COLOR, PREVIOUS_COLOR, color_name
from app.web.plot import WindowPlot
from app.web.policies import COMPARE_METHODS, LABEL_METHODS, METHOD_LABELS
from app.web.session import MAX_DENOISING_STEPS, MAX_SAMPLES, Session
from app.web.tasks import LABEL_TASKS, TARGET_HITS, TASK_LABELS, TASKS

_UNAVAILABLE = " (unavailable)"
#: Camera presets: the task from the side, where the windows' up and down (the drum's strike
#: or hover, the ladle's dip) are easiest to tell apart, or the whole scene.
VIEWS = ("Close-up (side)", "Overview")
#: The camera image is enlarged to this many pixels (nearest neighbour: the policy's pixels).
CAMERA_PX = 192
BLOCKED_RGB = np.array([230, 20, 20], dtype=np.uint8)


def _trained_instructions(task: str) -> tuple[str, ...]:
    from app import catalogue

    return tuple(catalogue.task(task).instructions)


def _default_encoder():
    from policy.language import get_text_encoder

    return get_text_encoder()


def camera_picture(image: np.ndarray, blocked: bool) -> np.ndarray:
    """The policy's (H, W, 3) frame enlarged for the panel; a red frame marks it blocked."""
    scale = max(1, CAMERA_PX // max(image.shape[:2]))
    big = np.repeat(np.repeat(np.asarray(image, dtype=np.uint8), scale, axis=0), scale, axis=1)
    if blocked:
        big = big.copy()
        edge = max(4, big.shape[0] // 24)
        big[:edge], big[-edge:], big[:, :edge], big[:, -edge:] = (BLOCKED_RGB,) * 4
    return big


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
        self._drawn_plan: Plan | None = None
        self._shown_task: str | None = None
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

        self.instruction = gui.add_text(
            "Instruction", initial_value=TASKS[session.task].first_instruction
        )
        self.run = gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY)
        self.run.on_click(lambda event: self.on_run())
        self.feedback = gui.add_markdown("")
        self.message = gui.add_markdown("")

        self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE, disabled=True)

        @self.pause.on_click
        def _(event: viser.GuiEvent) -> None:
            if self.pause.disabled:
                return
            session.request_pause(self.pause.label == "Pause").result(10)
            self.draw(session.sync())

        self.reset = gui.add_button("Reset", icon=viser.Icon.REFRESH)

        @self.reset.on_click
        def _(event: viser.GuiEvent) -> None:
            session.request_reset().result(30)
            self.feedback.content = "Reset: a new episode (the instruction is kept)."
            self.draw(session.sync())

        self.camera = gui.add_image(
            np.zeros((CAMERA_PX, CAMERA_PX, 3), np.uint8),
            label="Robot camera (what the policy sees)",
            format="png",
        )
        self.occlude = gui.add_checkbox(
            "Occlude camera",
            initial_value=False,
            hint="Blocks the robot's camera (the board is see-through here, opaque to the "
            "policy). Reset clears it.",
        )

        @self.occlude.on_update
        def _(event: viser.GuiEvent) -> None:
            if self._is_syncing():
                return
            try:
                session.request_occluded(bool(self.occlude.value)).result(10)
            except Exception as exc:
                self.feedback.content = f"Occlude camera: {exc}"

        self.plot = WindowPlot(server)
        self.spread = gui.add_markdown("")
        self.legend = gui.add_markdown("")
        self.hint = gui.add_markdown("")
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

        self.policy_folder = gui.add_folder("Policy")
        with self.policy_folder:
            self.policy = gui.add_dropdown(
                "Policy", options=tuple(METHOD_LABELS.values()), initial_value="Expert"
            )

            @self.policy.on_update
            def _(event: viser.GuiEvent) -> None:
                if self._is_syncing():
                    return
                self.on_policy(self.policy.value)

            self.availability = gui.add_markdown("")
            self.compare = gui.add_checkbox(
                "Compare",
                initial_value=session.options.compare,
                hint="Also sample the other diffusion method from the same observation.",
            )

            @self.compare.on_update
            def _(event: viser.GuiEvent) -> None:
                session.set_options(compare=bool(self.compare.value))

            self.compare_with = gui.add_dropdown(
                "Compare with",
                options=tuple(METHOD_LABELS[m] for m in COMPARE_METHODS),
                initial_value=METHOD_LABELS[session.options.partner(session.options.method)],
                hint="The method Compare samples beside the running policy (the same "
                "observation and previous window): Diffusion Policy, Diff-Control or BID.",
            )

            @self.compare_with.on_update
            def _(event: viser.GuiEvent) -> None:
                if self._is_syncing():
                    return
                self.on_compare_with(self.compare_with.value)

            self.samples = gui.add_slider(
                "Samples",
                min=1,
                max=MAX_SAMPLES,
                step=1,
                initial_value=session.options.num_samples,
            )
            self.samples.on_update(lambda event: self._set_option("num_samples", self.samples))
            # Until it is moved, each policy uses its own configured number of steps.
            self.denoising = gui.add_slider(
                "Denoising steps", min=1, max=MAX_DENOISING_STEPS, step=1, initial_value=10
            )
            self.denoising.on_update(
                lambda event: self._set_option("denoising_steps", self.denoising)
            )
        self.task_changed(session.task)

    # ---- callbacks ----------------------------------------------------------------------
    def encoder(self):
        if self._encoder is None:
            self._encoder = _default_encoder()
        return self._encoder

    def on_run(self) -> bool:
        """Check the instruction; start the selected policy if it passes. Returns whether a
        run was started."""
        session = self.session
        task = session.frame.task
        if not TASKS[task].robot:
            self.feedback.content = "The cosine toy has no instruction: move the **Phase** slider."
            return False
        try:
            check = TASKS[task].check(
                self.instruction.value, self._instructions(task), self.encoder()
            )
        except Exception as exc:  # the encoder could not load: say so, keep the server up
            self.feedback.content = f"The instruction could not be embedded: {exc}"
            return False
        self.feedback.content = check.message
        if not check.ok:
            return False
        text = self.instruction.value.strip()
        method = LABEL_METHODS[self.policy.value.removesuffix(_UNAVAILABLE)]
        embedding = check.embedding
        if method != "expert":  # a policy is given the training instruction the text reads as
            try:
                reading = grounding(task, self.encoder()).read(text)
                embedding = self.encoder().encode([reading.instruction])[0]
            except Exception as exc:
                self.feedback.content = f"The instruction could not be read: {exc}"
                return False
            if reading.changed:
                self.feedback.content = (
                    f"Read as \u201c{reading.instruction}\u201d, the training instruction "
                    f"the policy is given (similarity {reading.similarity:.2f})."
                )
        try:
            session.request_run(method, text, embedding).result(60)
        except Exception as exc:
            self.feedback.content = f"{check.message}\n\nCould not start: {exc}"
            return False
        self.draw(session.sync())
        return True

    def on_policy(self, label: str) -> None:
        method = LABEL_METHODS[label.removesuffix(_UNAVAILABLE)]
        task = self.session.frame.task
        why = self.session.policies.available(task).get(method)
        if why is not None:
            self.feedback.content = f"{METHOD_LABELS[method]} is unavailable: {why}."
            with self._sync():
                self.policy.value = self._method_label(self.session.options.method)
            return
        options = self.session.set_options(method=method)
        with self._sync():  # the partner shown follows the running method unless one was chosen
            self.compare_with.value = METHOD_LABELS[options.partner(method)]
        self._enable_sampling(method)
        self._show_legend(self.session.frame, method)

    def on_compare_with(self, label: str) -> None:
        """Compare samples this method from the next replan on (its label, as listed)."""
        method = LABEL_METHODS.get(label)
        if method not in COMPARE_METHODS:
            self.feedback.content = f"Refused: Compare with {label!r} is not offered."
            return
        self.session.set_options(compare_with=method)
        self._show_legend(self.session.frame, self.session.options.method)

    def _enable_sampling(self, method: str) -> None:
        """The sampling controls do nothing for the scripted expert: off while it is chosen."""
        expert = method == "expert"
        for handle in (self.compare, self.compare_with, self.samples, self.denoising):
            handle.disabled = expert

    def refused(self, why: str) -> None:
        """A value a browser sent was refused or clamped (from `GuiGate`)."""
        self.feedback.content = f"Refused: {why}"

    def _set_option(self, name: str, handle) -> None:
        try:
            self.session.set_options(**{name: int(handle.value)})
        except ValueError as exc:  # a value set from Python outside the bounds
            self.feedback.content = str(exc)

    # ---- updates from the session -------------------------------------------------------
    def task_changed(self, task: str) -> None:
        """Refill the task-dependent widgets (policies, visibility, instruction)."""
        session = self.session
        self._shown_task = task
        available = session.policies.available(task)
        robot = TASKS[task].robot
        with self._sync():
            self.task.value = TASK_LABELS[task]
            options = [self._method_label(m, available) for m in METHOD_LABELS]
            if not robot:
                options = [o for o in options if not o.startswith("Expert")]
            self.policy.options = tuple(options)
            self.policy.value = self._method_label(session.options.method, available)
            self.compare.value = session.options.compare
            self.compare_with.value = METHOD_LABELS[session.options.partner(session.options.method)]
            self.occlude.value = False
        self._enable_sampling(session.options.method if robot else "diff_control")
        by_reason: dict[str, list[str]] = {}
        for m, why in available.items():
            if why is not None and m != "expert":
                # "no checkpoint for duck (expected /path/...)": the path is for the docs.
                short = re.sub(r"\s*\(expected [^)]*\)", "", why)
                by_reason.setdefault(short, []).append(METHOD_LABELS[m])
        self.availability.content = "\n".join(
            f"Unavailable: {', '.join(names)} ({why})." for why, names in by_reason.items()
        )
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
            self.compare_with,
            self.availability,
            self.plot.handle,
            self.spread,
            self.legend,
            self.message,
        ):
            handle.visible = robot
        self.hits.visible = task == "drum"
        self.duck_height.visible = task == "duck"
        self.instruction.value = TASKS[task].first_instruction
        self.feedback.content = (
            f"**{TASK_LABELS[task]}**: press **Run** to watch Diff-Control (blue) and "
            "Diffusion Policy (orange) sample windows from the same observation."
            if robot
            else ""
        )
        self._image_key = None
        self._drawn_plan = None
        self.plot.show(task, None, METHOD_LABELS)
        self.spread.content = ""
        self._show_legend(self.session.frame, session.options.method)

    def draw(self, frame: Frame) -> None:
        """Show one published frame (called on the simulation thread)."""
        if frame.task != self._shown_task or not TASKS[frame.task].robot:
            return
        self.status.value = frame.status
        if frame.hits is not None:
            asked = TARGET_HITS if frame.target_hits is None else frame.target_hits
            self.hits.value = f"{frame.hits} of {asked}"
        self.duck_height.value = (
            "" if frame.duck_height is None else f"{100 * frame.duck_height:.1f}"
        )
        self.elapsed.value = f"{frame.elapsed:.1f}"
        self.gap.value = "" if frame.execution_gap_cm is None else f"{frame.execution_gap_cm:.2f}"
        self.latency.value = (
            ""
            if frame.latency_ms is None
            else f"{frame.latency_ms:.0f} ({_delay(frame)}{frame.late_windows} of "
            f"{frame.replans} late)"
        )
        rtf = "" if frame.realtime_factor is None else f", {frame.realtime_factor:.2f}x real time"
        browser = "" if frame.browser_hz is None else f", browser draws {frame.browser_hz:.1f}/s"
        stream = "paused" if frame.stream_hz <= 0 else f"{frame.stream_hz:.1f} Hz"
        self.stream.value = stream + rtf + browser
        paused = frame.status == "paused"
        if self.pause.label != ("Resume" if paused else "Pause"):
            self.pause.label = "Resume" if paused else "Pause"
            self.pause.icon = viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE
        self.pause.disabled = not frame.running
        self.message.content = frame.message
        self.hint.content = frame.hint
        if self.occlude.value != frame.occluded:
            with self._sync():
                self.occlude.value = frame.occluded
        self._show_camera(frame)
        if frame.plan is not self._drawn_plan:
            self._drawn_plan = frame.plan
            self.plot.show(frame.task, frame.plan, METHOD_LABELS)
            self.spread.content = spread_text(frame)
            self._show_legend(frame, frame.method)

    def _show_camera(self, frame: Frame) -> None:
        if frame.image is None:
            return
        key = (id(frame.image), frame.occluded)
        if key != self._image_key:
            self._image_key = key
            self.camera.image = camera_picture(frame.image, frame.occluded)
            self.camera.label = (
                "Robot camera: BLOCKED by the occluder (red frame)"
                if frame.occluded
                else "Robot camera (what the policy sees)"
            )

    # ---- helpers ------------------------------------------------------------------------
    def _method_label(self, method: str, available: dict | None = None) -> str:
        if available is None:
            available = self.session.policies.available(self.session.frame.task)
        label = METHOD_LABELS[method]
        return label if available.get(method) is None else label + _UNAVAILABLE

    def _show_legend(self, frame: Frame, method: str) -> None:
        """The colours of what is drawn now (or will be at the first replan)."""
        plan = frame.plan
        lines = []
        if method == "expert" and (plan is None or frame.method == "expert"):
            lines.append("Expert: the scripted demonstrator (no sampled windows)")
        elif plan is None:
            lines.append(
                f"{color_name(method)}: {METHOD_LABELS[method]}'s sampled windows "
                "(from the first replan on)"
            )
            other = self.session.options.partner(method)
            if self.compare.value:
                lines.append(f"{color_name(other)}: {METHOD_LABELS[other]}'s (Compare)")
        else:
            lines.append(
                f"{color_name(plan.method)}: {METHOD_LABELS[plan.method]}'s "
                f"{len(plan.samples)} sampled windows; the thick one is executed"
            )
            if plan.compare_samples is not None and plan.compare_method is not None:
                lines.append(
                    f"{color_name(plan.compare_method)}: {METHOD_LABELS[plan.compare_method]}'s "
                    f"{len(plan.compare_samples)} from the same observation (Compare)"
                )
            if plan.prev_window is not None:
                lines.append(f"{PREVIOUS_COLOR[1]}: the previous window (Diff-Control's condition)")
        if frame.path is not None and len(frame.path) >= 2:
            lines.append(f"{EXECUTED_COLOR[1]}: the path the tool has executed")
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


def spread_text(frame: Frame) -> str:
    """How far apart each method's samples of the drawn replan are, in the task's words."""
    plan = frame.plan
    if plan is None:
        return ""
    view = TASKS[frame.task]
    target = None if plan.target is None else np.asarray(plan.target)
    lines = [f"**How far apart the samples are** (replan at step {plan.step}):"]
    sets = [(plan.method, plan.samples)]
    if plan.compare_method is not None and plan.compare_samples is not None:
        sets.append((plan.compare_method, plan.compare_samples))
    for method, samples in sets:
        spread = view.spread(np.asarray(samples), target, None)
        lines.append(f"- {METHOD_LABELS[method]} ({color_name(method)}): {spread.text}")
    return "\n".join(lines)


def _delay(frame: Frame) -> str:
    """The delay a window took to arrive ("1-step delay, "), when the world did not wait."""
    if not frame.asynchronous or frame.delay_steps is None:
        return ""
    return f"{frame.delay_steps}-step delay, "
