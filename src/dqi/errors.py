"""Errors raised where data enters the project: each names the file, line or value at fault."""

from __future__ import annotations


class DQIError(Exception):
    """Base class of the errors `dqi` raises on bad input; the CLI prints them without a traceback."""


class DataError(DQIError, ValueError):
    """Malformed or missing input data.

    Args:
        message: what is wrong, in words a user can act on.
        path: the file at fault, when there is one.
        line: 1-based line number (text formats) or entry index (JSON lists), when known.
    """

    def __init__(self, message: str, path: str | None = None, line: int | None = None) -> None:
        self.message = message
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class ConfigError(DQIError, ValueError):
    """A bad flag, spec string or configuration value."""


def yaml_problem(error: Exception) -> str:
    """A PyYAML error in one line: what is wrong and where ("line 1, column 9"), without the quoted source."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None) or (str(error).strip().splitlines() or [type(error).__name__])[0]
    return problem + (f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else "")
