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


def checkpoint_refusal(error: Exception) -> str:
    """The message for a file `torch.load(weights_only=True)` refused, without PyTorch's advice.

    PyTorch's own message says that loading with `weights_only=False` "will likely succeed": for a file
    from elsewhere that is the advice to run its code. We never pass it on.
    """
    text = str(error)
    if "Unsupported global" in text or "GLOBAL" in text:
        return ("not a plain-weights checkpoint: the file holds objects other than tensors, numbers and "
                "strings, and loading it could run code it carries; it is refused. Use a checkpoint written "
                "by `dqi train` (or export one from code you trust)")
    if "Weights only load failed" in text:  # not a pickle the weights-only reader can follow: garbage
        cause = text.split("WeightsUnpickler error:", 1)[1].strip() if "WeightsUnpickler error:" in text else ""
        first = cause.splitlines()[0] if cause else "not a PyTorch file of plain weights"
        return f"not a readable checkpoint ({first[:200]})"
    first = text.strip().splitlines()[0] if text.strip() else type(error).__name__
    return f"not a readable checkpoint ({first[:200]})"
