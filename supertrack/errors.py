"""Errors that the CLI reports as one clear line (exit status 2, no traceback)."""

from __future__ import annotations


class SupertrackError(Exception):
    """A user-facing error: bad input, bad setting, missing data."""


class MocapError(SupertrackError):
    """Bad motion-capture input, located at a file and (where known) a line.

    Example: ``MocapError("wrong number of channel values: expected 69, got 68", path, line=312)``
    prints as ``walk.bvh:312: wrong number of channel values: expected 69, got 68``.
    """

    def __init__(self, message: str, path: str | None = None, line: int | None = None):
        self.message = message
        self.path = path
        self.line = line
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + message)
