"""Every GUI value a browser sends is checked on the server before viser applies it.

viser applies a browser's `GuiUpdateMessage` to the widget, rebroadcasts it to every other
tab and only then runs the widget's callbacks; it checks no bounds, and a message may set any
property (a slider's `max`, a dropdown's `options`). A page that is not the demo's own, or a
modified one, could set Samples to 3000, Denoising steps to -7, the task to "Pancake" or send
a 2 MB instruction to every tab. `GuiGate` sits in front of viser's handler: only `value`
may change; a slider's value is clamped to the widget's own bounds and step, a dropdown's must
be one of its options, a checkbox's a bool, a text's a string of at most `MAX_TEXT` characters,
a button's True. A refused value is never applied or broadcast: the sender's widget is sent the
current value back and the panel says what was refused. A widget may have a check of its own
(`GuiGate.check`).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from typing import Any

import viser
from viser import _messages

#: Longest text any text widget accepts from a browser (the instruction gate's own limit is
#: lower; this one only keeps large payloads off the wire).
MAX_TEXT = 200


class Refused(ValueError):
    """A GUI value the server does not accept; the message says why, in the panel's words."""


def _label(handle) -> str:
    return str(getattr(handle, "label", "") or "a control")


def default_check(handle, value: Any) -> Any:
    """The value to apply for `handle` (clamped where that makes sense); raises Refused."""
    label = _label(handle)
    if isinstance(handle, viser.GuiButtonHandle):
        if value is not True:
            raise Refused(f"{label}: a button can only be pressed.")
        return True
    if isinstance(handle, viser.GuiCheckboxHandle):
        if not isinstance(value, bool):
            raise Refused(f"{label}: expected on or off, got {_short(value)}.")
        return value
    if isinstance(handle, viser.GuiDropdownHandle):
        if not isinstance(value, str) or value not in tuple(handle.options):
            raise Refused(
                f"{label}: {_short(value)} is not one of {', '.join(map(str, handle.options))}."
            )
        return value
    if isinstance(handle, viser.GuiSliderHandle | viser.GuiNumberHandle):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise Refused(f"{label}: expected a number, got {_short(value)}.")
        number = float(value)
        if not math.isfinite(number):
            raise Refused(f"{label}: expected a finite number, got {_short(value)}.")
        low, high = handle.min, handle.max
        clamped = number
        if low is not None:
            clamped = max(float(low), clamped)
        if high is not None:
            clamped = min(float(high), clamped)
        step = handle.step
        if step:
            base = float(low) if low is not None else 0.0
            clamped = base + round((clamped - base) / float(step)) * float(step)
        if isinstance(handle.value, int):
            clamped = int(round(clamped))
        if clamped != number:
            raise Clamped(
                f"{label}: {_short(value)} is outside {low}..{high}; set to {clamped}.", clamped
            )
        return clamped
    if isinstance(handle, viser.GuiTextHandle):
        if not isinstance(value, str):
            raise Refused(f"{label}: expected text, got {_short(value)}.")
        if len(value) > MAX_TEXT:
            raise Refused(
                f"{label}: {len(value)} characters is too long (at most {MAX_TEXT}); not applied."
            )
        return value
    raise Refused(f"{label} cannot be changed from the page.")


class Clamped(Refused):
    """A value moved into the widget's bounds; `value` is what is applied instead."""

    def __init__(self, message: str, value: Any) -> None:
        super().__init__(message)
        self.value = value


def check_report(value: Any) -> str:
    """A page's drawing report ("fps=<rate> frame=<n>", see streaming.py) or Refused."""
    from app.web.streaming import is_report

    if not isinstance(value, str) or not is_report(value):
        raise Refused(f"Browser report: {_short(value)} is not a report.")
    return value


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


class GuiGate:
    """Checks every GUI update from the browsers before viser handles it.

    Args:
        server: the viser server.
        on_refused: `on_refused(message)` for every refused or clamped value (called on
            viser's event loop: keep it quick).
    """

    def __init__(self, server: viser.ViserServer, on_refused: Callable[[str], None]) -> None:
        self.server = server
        self.on_refused = on_refused
        self._checks: dict[str, Callable[[Any], Any]] = {}
        self.refused: list[str] = []
        # viser's own handler, taken out of the dispatch and called from ours (no public API
        # lets a server check a value before it is applied and rebroadcast).
        self._websock = server._websock_server
        self._apply = server.gui._handle_gui_updates
        self._websock.unregister_handler(_messages.GuiUpdateMessage, self._apply)
        self._websock.register_handler(_messages.GuiUpdateMessage, self._handle)

    def check(self, handle, check: Callable[[Any], Any], broadcast: bool = True) -> None:
        """Use `check(value) -> value to apply` (raising Refused) for `handle`; with
        `broadcast=False` its values are not sent to the other tabs (a page's own report)."""
        self._checks[handle._impl.uuid] = check
        if not broadcast:
            handle._impl.sync_cb = None

    async def _handle(self, client_id, message: _messages.GuiUpdateMessage) -> None:
        handles = self.server.gui._gui_input_handle_from_uuid
        handle = handles.get(message.uuid)
        if handle is None:
            return
        updates = dict(message.updates)
        if set(updates) != {"value"}:
            names = ", ".join(sorted(str(k) for k in updates if k != "value"))
            self._refuse(handle, f"{_label(handle)}: only its value can change, not {names}.")
            return
        check = self._checks.get(message.uuid) or (lambda v: default_check(handle, v))
        try:
            value = check(updates["value"])
        except Clamped as clamped:
            self._note(str(clamped))
            value = clamped.value
            # The sender's widget shows the value it sent: show it the clamped one.
            self._send_value(handle, value)
        except Refused as refused:
            self._refuse(handle, str(refused))
            return
        except Exception as exc:  # a check that breaks refuses, never crashes the server
            self._refuse(handle, f"{_label(handle)}: refused ({type(exc).__name__}).")
            return
        await self._apply(client_id, _messages.GuiUpdateMessage(message.uuid, {"value": value}))

    def _refuse(self, handle, why: str) -> None:
        self._note(why)
        if not isinstance(handle, viser.GuiButtonHandle):
            self._send_value(handle, handle.value)

    def _send_value(self, handle, value) -> None:
        self._websock.queue_message(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))

    def _note(self, why: str) -> None:
        self.refused.append(why)
        del self.refused[:-50]
        try:
            self.on_refused(why)
        except Exception:
            pass
