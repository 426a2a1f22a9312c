"""Exception types: every user-facing failure names the file and the problem."""

from __future__ import annotations

from os import PathLike


class O2GError(Exception):
    """Base class of all errors the CLI reports as a one-line message."""


class InputError(O2GError):
    """Bad input file or value.

    Args:
        path: The offending file (or ``None`` when the input is not a file).
        problem: What is wrong, in words a user can act on.
    """

    def __init__(self, path: str | PathLike[str] | None, problem: str) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class ConfigError(O2GError):
    """Unknown preset, unknown key or a value of the wrong type."""


class StageNotBuiltError(O2GError):
    """A stage or option that this version does not implement."""
