"""Errors a user can act on. The CLI prints them as one line instead of a traceback."""


class SceneError(Exception):
    """Base class for bad input to the scenes layer (unknown task, bad action, bad dataset)."""


class ActionError(SceneError, ValueError):
    """An action that cannot be executed (wrong shape, NaN or infinite values)."""


class DatasetError(SceneError):
    """A dataset path that cannot be written or resumed (another task, not a dataset, ...).

    Collection's error, raised while `diffcontrol collect` writes a store. Its namesake
    `policy.errors.DatasetError` is training's, raised while a store is read into windows. Two
    classes on purpose: `scenes` and `policy` never import each other and no third package sits
    under both, so each layer's errors derive from its own base (`SceneError`, `PolicyError`),
    which `app.cli` prints as one line; a caller who wants either catches those bases.
    """
