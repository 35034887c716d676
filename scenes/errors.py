"""Errors a user can act on. The CLI prints them as one line instead of a traceback."""


class SceneError(Exception):
    """Base class for bad input to the scenes layer (unknown task, bad action, bad dataset)."""


class ActionError(SceneError, ValueError):
    """An action that cannot be executed (wrong shape, NaN or infinite values)."""


class DatasetError(SceneError):
    """A dataset path that cannot be written or resumed (another task, not a dataset, ...)."""
