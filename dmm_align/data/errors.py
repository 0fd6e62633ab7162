"""Errors for bad input data: each names the file or key and the problem."""

from __future__ import annotations

from pathlib import Path

__all__ = ["DataError"]


class DataError(ValueError):
    """Raised for unreadable, missing or inconsistent input data.

    Attributes:
        path: the offending file (or None for a config key).
        problem: what is wrong with it.
    """

    def __init__(self, path: Path | str | None, problem: str) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)
