"""Checks of config dicts where they enter a dataclass (model, preprocessing and detector configs)."""

from __future__ import annotations

import dataclasses
import difflib

from dqi.errors import ConfigError

__all__ = ["check_keys"]


def check_keys(cls, data: dict, what: str) -> None:
    """Raise ConfigError unless `data` is a dict whose keys are all fields of dataclass `cls`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{what} must be a mapping, got {type(data).__name__}")
    names = [field.name for field in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else f" (known: {', '.join(names)})"
            raise ConfigError(f"unknown key {key!r} in {what}{hint}")
