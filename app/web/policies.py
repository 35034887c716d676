"""Which policies the demo can run for a task, and loading them once.

The methods come from the shipped checkpoints (`app.checkpoints`); a method without a
checkpoint is listed with the reason it cannot run, and never crashes the server. The
scripted expert of the robot tasks is always available.
"""

from __future__ import annotations

import threading
from typing import Any

from app import catalogue

#: The panel's order: the method the project is about, the stateless diffusion policy it is
#: compared with, the other baselines, the scripted expert.
_ORDER = ("diff_control", "diffusion_policy")
#: Method names as they appear in the panel (labels from the catalogue), in the panel's order.
METHOD_LABELS: dict[str, str] = {
    name: catalogue.method(name).label
    for name in (*_ORDER, *(m for m in catalogue.method_names() if m not in _ORDER), "expert")
}
LABEL_METHODS = {label: method for method, label in METHOD_LABELS.items()}


#: What Compare can sample beside the running policy: the stochastic methods, whose samples
#: show a distribution (a regression baseline's N windows are one window N times).
COMPARE_METHODS: tuple[str, ...] = tuple(
    m for m in METHOD_LABELS if m != "expert" and catalogue.method(m).spec.stochastic
)


def compare_partner(method: str) -> str:
    """The policy whose samples `Compare` overlays: the other of the two diffusion methods;
    for BID (Diffusion Policy decoded statefully without training), Diff-Control, the
    stateful method it is the training-free rival of."""
    return "diffusion_policy" if method == "diff_control" else "diff_control"


class PolicyBook:
    """Availability and cached executors per (task, method).

    Args:
        device: torch device the policies run on.
        loader: `load_executor(task, method, device)`; defaults to `app.checkpoints`'.
        availability: `available_methods(task) -> {method: None | reason}`; defaults to
            `app.checkpoints`'. Tests pass small fakes.
    """

    def __init__(self, device: str = "cpu", loader=None, availability=None) -> None:
        self.device = device
        self._loader = loader
        self._availability = availability
        self._executors: dict[tuple[str, str], Any] = {}
        self._errors: dict[tuple[str, str], str] = {}
        self._available: dict[str, dict[str, str | None]] = {}
        self._lock = threading.RLock()

    def available(self, task: str, refresh: bool = False) -> dict[str, str | None]:
        """{method: None if it can run, else why not}, every method of `METHOD_LABELS`.

        The checkpoint folders are read once per task (again with `refresh`)."""
        with self._lock:
            if refresh or task not in self._available:
                self._available[task] = self._list(task)
            out = dict(self._available[task])
            for (t, method), why in self._errors.items():
                if t == task:
                    out[method] = why
            return out

    def _list(self, task: str) -> dict[str, str | None]:
        out: dict[str, str | None] = {}
        try:
            found = dict(self._availability_fn()(task))
        except Exception as exc:  # a missing module or a broken asset folder
            found = {}
            default_reason = f"checkpoints cannot be listed ({_one_line(exc)})"
        else:
            default_reason = "no checkpoint for this task"
        for method in METHOD_LABELS:
            if method == "expert":
                out[method] = None if task in ("duck", "drum") else "the toy has no expert"
            else:
                out[method] = found.get(method, default_reason)
        return out

    def executor(self, task: str, method: str):
        """The `WindowExecutor` of a method (loaded on first use, then shared).

        Raises:
            RuntimeError: with the reason if it cannot be loaded (remembered as unavailable).
        """
        key = (task, method)
        with self._lock:
            if key in self._executors:
                return self._executors[key]
            if key in self._errors:
                raise RuntimeError(self._errors[key])
            try:
                executor = self._loader_fn()(task, method, device=self.device)
            except Exception as exc:
                self._errors[key] = f"failed to load: {_one_line(exc)}"
                raise RuntimeError(self._errors[key]) from exc
            self._executors[key] = executor
            return executor

    def _availability_fn(self):
        if self._availability is not None:
            return self._availability
        from app import checkpoints

        return checkpoints.available_methods

    def _loader_fn(self):
        if self._loader is not None:
            return self._loader
        from app import checkpoints

        return checkpoints.load_executor


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
