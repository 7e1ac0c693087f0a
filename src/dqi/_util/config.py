"""Checks of config dicts where they enter a dataclass (model, preprocessing and detector configs), and the one
YAML reader of a user's config files (`load_yaml`)."""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import types
import typing
from collections.abc import Mapping

import yaml

from dqi.errors import ConfigError

__all__ = ["check_keys", "check_field_types", "config_from_dict", "config_to_dict", "load_yaml"]


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader (no tags that build objects) that refuses a key given twice in one mapping.

    `yaml.safe_load` keeps the last of `epochs: 3` and `epochs: 50` without a word; a config file that says
    two things is refused instead, naming the key and its line.
    """

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # keys merged in (`<<: *base`) may be given again: that is what a merge means
                key = self.construct_object(key_node, deep=deep)
                try:
                    first = seen.setdefault(key, key_node)
                except TypeError:  # an unhashable key: the base class says so
                    break
                if first is not key_node:
                    raise yaml.constructor.ConstructorError(
                        "while reading a mapping", node.start_mark,
                        f"found the key {key!r} twice (first on line {first.start_mark.line + 1})",
                        key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str):
    """`yaml.safe_load(text)`, refusing duplicate keys and nesting deeper than the stack (`yaml.YAMLError`, as
    every other YAML problem: PyYAML's scanner and composer recurse once per level)."""
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise yaml.YAMLError("nested too deeply") from None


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


def config_to_dict(config) -> dict:
    """The fields of a config dataclass as plain values, for YAML, JSON and checkpoints.

    A nested config dataclass becomes its own dict, a tuple a list; other values are copied. The inverse is
    `config_from_dict`.
    """
    return {item.name: _plain(getattr(config, item.name)) for item in dataclasses.fields(config)}


def _plain(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, tuple):
        return [_plain(item) for item in value]
    return copy.deepcopy(value)


def config_from_dict(cls, data: dict, *, where: str | None = None, check_types: bool = False):
    """Dataclass `cls` built from a mapping of its fields (`config_to_dict` output, a config file's mapping).

    Args:
        cls: a config dataclass.
        data: field name -> value; fields left out take their defaults.
        where: what `data` is, named in errors (a file, "preprocess config"); the class name by default.
        check_types: check every value against its field's annotation first (`check_field_types`).

    A field whose annotation is a dataclass and whose value a mapping is built by that class's own `from_dict`
    (which may read older layouts) or else by this function; a list for a tuple field becomes a tuple.

    Raises:
        ConfigError: `data` is not a mapping, holds a key that is no field (with the close matches), or, with
            `check_types`, a value of the wrong type; or what the dataclass itself refuses.
    """
    where = cls.__name__ if where is None else where
    check_keys(cls, data, where)
    hints = _field_types(cls)
    values = dict(data)
    for key, value in values.items():
        wanted = hints[key]
        if dataclasses.is_dataclass(wanted) and isinstance(wanted, type) and isinstance(value, Mapping):
            values[key] = wanted.from_dict(dict(value)) if hasattr(wanted, "from_dict") \
                else config_from_dict(wanted, dict(value), where=f"{where}: {key}")
        elif typing.get_origin(wanted) is tuple and isinstance(value, list):
            values[key] = tuple(value)
    if check_types:
        values = check_field_types(cls, values, where)
    return cls(**values)


@functools.cache
def _field_types(cls) -> dict:
    """Field name -> its annotation, resolved (`from __future__ import annotations` keeps them as strings)."""
    return typing.get_type_hints(cls)


# -- value types -----------------------------------------------------------------------------------
_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string", dict: "a mapping"}


def _accepted(annotation) -> tuple[set[type], bool]:
    """(types, None allowed) of a field annotation such as `int`, `str | None`, `dict`."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        members = typing.get_args(annotation)
    else:
        members = (annotation,)
    plain = {typing.get_origin(member) or member for member in members}
    return plain - {type(None)}, type(None) in plain


def _fits(value, wanted: type) -> bool:
    if wanted is bool:
        return isinstance(value, bool)
    if wanted is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if wanted is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, wanted)


def _described(value, wanted: set[type]) -> str:
    """What a wrong value is, with the likely fix for a number or boolean that YAML read as text."""
    if not isinstance(value, str):
        return f"{value!r} ({type(value).__name__})"
    text = f"the string {value!r}"
    if bool in wanted and value.lower() in ("true", "false", "yes", "no", "on", "off"):
        return text + " (write it without quotes)"
    if not wanted & {int, float}:
        return text
    try:
        number = float(value)
        bare = yaml.safe_load(value)
    except (ValueError, yaml.YAMLError):
        return text
    if isinstance(bare, (int, float)) and not isinstance(bare, bool):
        return text + " (write it without quotes)"
    if math.isfinite(number):  # PyYAML reads 2e-5 (no dot, no sign) as text, 2.0e-05 as a number
        return text + f" (YAML reads {value} as text; write {yaml.safe_dump(number).splitlines()[0]})"
    return text


def check_field_types(cls, values: dict, source: str) -> dict:
    """`values` checked against the field annotations of dataclass `cls`; integers for float fields become floats.

    Args:
        cls: a dataclass whose annotations are bool, int, float, str, dict or their `| None` forms.
        values: field name -> value (unknown names are left to `check_keys`).
        source: named in the error, e.g. the config file.

    Raises:
        ConfigError: "SOURCE: KEY must be TYPE, got VALUE".
    """
    hints = _field_types(cls)
    checked = dict(values)
    for key, value in values.items():
        if key not in hints:
            continue
        wanted, optional = _accepted(hints[key])
        if value is None and optional:
            continue
        if not any(_fits(value, kind) for kind in wanted):
            words = " or ".join(_WORDS.get(kind, kind.__name__) for kind in sorted(wanted, key=str))
            raise ConfigError(f"{source}: {key} must be {words}{' (or null)' if optional else ''}, "
                              f"got {_described(value, wanted)}")
        if float in wanted and int not in wanted:
            checked[key] = float(value)
    return checked
