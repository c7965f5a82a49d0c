"""Errors raised for bad input: each names the offending file and the problem."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """A dataset file is missing, malformed or inconsistent.

    The message always starts with the file (or folder) concerned, so a user can find it.
    """

    def __init__(self, path: str | Path | None, problem: str) -> None:
        self.path = Path(path) if path is not None else None
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)

    def __reduce__(self):
        # Pickle by the constructor's own two arguments (worker processes send errors back).
        return (type(self), (self.path, self.problem))


class MissingChannelError(DataError):
    """A scan lacks an input the model takes (e.g. no intensity for an intensity model).

    Attributes:
        channel: the missing input channel, e.g. ``"intensity"``.
    """

    def __init__(self, path: str | Path | None, problem: str, channel: str = "intensity"
                 ) -> None:
        super().__init__(path, problem)
        self.channel = channel

    def __reduce__(self):
        return (type(self), (self.path, self.problem, self.channel))
