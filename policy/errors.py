"""Errors a user can act on. The CLI prints them as one line instead of a traceback."""


class PolicyError(Exception):
    """Base class for bad input to the policy layer (config, shapes, data, checkpoints)."""


class ConfigError(PolicyError, ValueError):
    """An impossible configuration; the message names the field and the value."""


class CheckpointError(PolicyError):
    """A checkpoint directory that is missing, truncated, corrupt or for another method/task."""


class DatasetError(PolicyError):
    """A dataset that is missing, empty, corrupt or lacks a key the policy needs.

    Training's error, raised while a store is read; `scenes.errors.DatasetError` is
    collection's, raised while one is written. Two on purpose (the layers never import each
    other); see that class.
    """
