"""The error every stage raises for bad input or a failed build step."""

from __future__ import annotations


class StageError(ValueError):
    """A stage cannot produce its artifact from the given inputs and parameters.

    Parameters
    ----------
    key
        The config key path the problem traces back to (e.g. ``"tpwl.threshold"``), so a
        user knows which setting to change.
    message
        What is wrong, with the offending numbers.
    """

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message
