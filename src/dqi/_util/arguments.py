"""The one command-line grammar (docs/cli.md): the flags every command spells the same way.

A command's `add_arguments` takes its common flags from here (`add_dataset`, `add_labels`, `add_run`,
`add_out`, `add_restart`, `add_limit`, `add_device`, `add_batch_size`, `add_workers`,
`add_loader_workers`), so one spelling, metavar and meaning holds across commands; `Parser` and
`HelpFormatter` are what `dqi.cli` builds every parser with. A command whose settings are a dataclass
declares each option once, on its field (`option`), and gets its flags from `add_config_arguments`.
tests/test_cli.py walks every command's parser against these rules.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

from dqi.errors import ConfigError

__all__ = ["GivenAction", "HelpFormatter", "Parser", "add_batch_size", "add_config_arguments", "add_dataset",
           "add_device", "add_labels", "add_limit", "add_loader_workers", "add_out", "add_restart", "add_run",
           "add_workers", "check_device", "config_values", "given", "non_negative_int", "option", "positive_int",
           "parse_range", "workers_count"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's defaults formatter, quiet where a default says nothing: None, False, required flags."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False or action.required or action.nargs == 0:
            return action.help or ""
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors name the sub-command; a flag is spelled whole (no abbreviations).

    `strict`: unknown arguments are an error of this parser (with its usage), not of the top-level one.
    `allow_abbrev` is off: a prefix such as `--batch` for `--batch-size` would be a spelling nobody
    documented, and one that a new flag sharing the prefix would break.
    """

    def __init__(self, *args, strict: bool = False, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self.strict = strict

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        if self.strict and extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras


def _record_given(namespace: argparse.Namespace, dest: str) -> None:
    namespace._given = {*getattr(namespace, "_given", ()), dest}


class GivenAction(argparse.Action):
    """`store` (or, with nargs=0, `store_const`) that also records the dest in `namespace._given`.

    For flags whose defaults another source may override (`dqi train --config FILE`): the parser shows
    the real defaults, and only the flags given are laid over the file.
    """

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        setattr(namespace, self.dest, self.const if self.nargs == 0 else values)
        _record_given(namespace, self.dest)


def given(namespace: argparse.Namespace) -> set[str]:
    """The dests of the `GivenAction` flags given on the command line."""
    return set(getattr(namespace, "_given", ()))


# -- flags from a settings dataclass: each option declared, typed and documented once ----------------------
def option(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | tuple[str, ...] | None = None,
           type: Callable[[str], Any] | None = None, metavar: str | None = None,
           choices: Collection[str] | None = None, no_help: str | None = None,
           default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field that is also a command-line flag (`add_config_arguments`); `help` is its help line.

    Args:
        flag: the flag's spelling, when not `--field-name` (`"--loader-workers"` for `workers`); for a
            boolean, the switches: one starting `--no-` stores False, any other True.
        type: argparse's `type` (e.g. `positive_int`), when not the annotation's own int, float, str or Path.
        metavar: when not the type's (`N` for integers, `X` for numbers, `VALUE` for strings).
        choices: the values allowed (checked by argparse, listed in the usage).
        no_help: the help of a tri-state boolean's `--no-NAME` switch (`bool | None`: both switches).
    """
    metadata = {"help": help, "flag": flag, "type": type, "metavar": metavar, "choices": choices,
                "no_help": no_help}
    metadata = {key: value for key, value in metadata.items() if value is not None}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=metadata)


_METAVARS = {int: "N", float: "X", str: "VALUE", Path: "PATH"}


def _annotated(annotation) -> tuple[type, bool]:
    """(the one type, None allowed) of `int`, `float | None`, `str`, ...; TypeError for anything else."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        members = set(typing.get_args(annotation))
    else:
        members = {annotation}
    kinds = members - {type(None)}
    if len(kinds) != 1 or next(iter(kinds)) not in (bool, *_METAVARS):
        raise TypeError(f"no flag for a field of type {annotation}: give it option(type=...) or skip it")
    return next(iter(kinds)), type(None) in members


def add_config_arguments(parser: argparse.ArgumentParser, config: type, *, skip: Collection[str] = (),
                         help: Mapping[str, str] | None = None) -> list[str]:
    """Add a flag for each field of dataclass `config` that has a help line; returns the fields added (the dests).

    A field's help is its `option(help=...)` (or `field(metadata={"help": ...})`), or `help[name]`, which
    wins; a field without one, or named in `skip`, gets no flag. The flag is `--name-with-dashes` (or
    `option(flag=...)`), its dest the field name, its default the field's (none: a required flag) and its
    type the annotation's: int, float, str, Path, their `| None` forms, and bool, which is a switch:
    `--name` when the default is False, `--no-name` when it is True, both for `bool | None`. Every flag
    records that it was given (`given`), so a config file can be laid under the command line.

    Example (the settings of a command, its flags, and the settings back from the parsed namespace):

    >>> @dataclasses.dataclass
    ... class Settings:
    ...     runs: int = option(3, "repetitions of each run", type=positive_int)
    ...     device: str = option("auto", "cpu, cuda or auto", metavar="DEVICE")
    ...     plots: bool = option(True, "draw no figures")
    ...     note: str = ""  # no help: not a flag
    >>> parser = Parser(prog="dqi example")
    >>> add_config_arguments(parser, Settings)
    ['runs', 'device', 'plots']
    >>> args = parser.parse_args(["--runs", "5", "--no-plots"])
    >>> Settings(**config_values(args, Settings)), sorted(given(args))
    (Settings(runs=5, device='auto', plots=False, note=''), ['plots', 'runs'])
    """
    hints = typing.get_type_hints(config)
    helps = dict(help or {})
    added = []
    for item in dataclasses.fields(config):
        meta = item.metadata
        text = helps.get(item.name, meta.get("help"))
        if not text or item.name in skip:
            continue
        kind, optional = _annotated(hints[item.name])
        if item.default is not dataclasses.MISSING:
            default, required = item.default, False
        elif item.default_factory is not dataclasses.MISSING:
            default, required = item.default_factory(), False
        else:
            default, required = None, True
        flags = meta.get("flag") or "--" + item.name.replace("_", "-")
        flags = (flags,) if isinstance(flags, str) else tuple(flags)
        if kind is bool:
            if "flag" not in meta:
                off = "--no-" + item.name.replace("_", "-")
                flags = (off,) if default is True else (flags[0], off) if optional else flags
            for flag in flags:
                value = not flag.startswith("--no-")
                line = meta.get("no_help", f"the opposite of {flags[0]}") if len(flags) > 1 and not value else text
                parser.add_argument(flag, dest=item.name, action=GivenAction, nargs=0, const=value,
                                    default=default, help=line)
        else:
            choices = meta.get("choices")
            metavar = meta.get("metavar", None if choices else _METAVARS[kind])
            parser.add_argument(*flags, dest=item.name, action=GivenAction,
                                type=meta.get("type", None if kind is str else kind),  # str: argparse's own
                                choices=None if choices is None else list(choices), metavar=metavar,
                                default=default, required=required, help=text)
        added.append(item.name)
    return added


def config_values(namespace: argparse.Namespace, config: type) -> dict[str, Any]:
    """The values in `namespace` of the fields of dataclass `config`: those `add_config_arguments` added, and any
    other attribute of a field's name (a command lays what it derives from its other flags over them)."""
    return {item.name: getattr(namespace, item.name) for item in dataclasses.fields(config)
            if hasattr(namespace, item.name)}


# -- the shared flags -------------------------------------------------------------------------------
def add_dataset(parser: argparse.ArgumentParser, *, required: bool = True, help: str | None = None) -> None:
    parser.add_argument("--dataset", metavar="SPEC", required=required,
                        help=help or "dataset FORMAT:PATH, e.g. kitti:data/kitti (docs/datasets.md)")


def add_labels(parser: argparse.ArgumentParser, *, many: bool = False, help: str | None = None) -> None:
    """`--labels FILE` (a `dqi label` Parquet file); `many`: `--labels FILE [FILE ...]`."""
    parser.add_argument("--labels", metavar="FILE", required=True, nargs="+" if many else None,
                        help=help or ("label Parquet files of `dqi label`, pooled" if many
                                      else "label Parquet file of `dqi label`"))


def add_run(parser: argparse.ArgumentParser, *, required: bool = True, help: str | None = None) -> None:
    """`--run PATH`: a trained model; a run folder of `dqi train` (its best.pt), a .pt checkpoint or an .onnx export."""
    parser.add_argument("--run", metavar="PATH", required=required,
                        help=help or "trained model: a `dqi train` run folder (its best.pt), a .pt checkpoint "
                                     "or an .onnx export of `dqi export`")


def add_out(parser: argparse.ArgumentParser, kind: str, help: str, *, required: bool = True,
            default: str | None = None) -> None:
    """`--out FILE` for a command that writes one file, `--out DIR` for one that writes a folder of them."""
    assert kind in ("FILE", "DIR"), kind
    parser.add_argument("--out", metavar=kind, required=required and default is None, default=default, help=help)


def add_restart(parser: argparse.ArgumentParser, what: str = "ignore the journal of an earlier run") -> None:
    """`--restart`: every command that resumes by default starts over with it; `what` says what it discards."""
    parser.add_argument("--restart", action="store_true", help=f"start over: {what} (without it, a rerun resumes)")


def add_limit(parser: argparse.ArgumentParser, what: str = "frames") -> None:
    parser.add_argument("--limit", type=positive_int, metavar="N", default=None,
                        help=f"use only the first N {what}")


def add_device(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    parser.add_argument("--device", metavar="DEVICE", default="auto",
                        help=help or "auto (CUDA when there is a GPU, else cpu), cpu, cuda or cuda:N")


def add_batch_size(parser: argparse.ArgumentParser, default: int, help: str = "frames per model call") -> None:
    parser.add_argument("--batch-size", type=positive_int, metavar="N", default=default, help=help)


def add_workers(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """`--workers N|auto`: processes (namespace: int, or None for auto)."""
    parser.add_argument("--workers", type=workers_count, metavar="N", default="auto",
                        help=help or "processes; auto: every core (with --backend ray: every CPU of the cluster)")


def add_loader_workers(parser: argparse.ArgumentParser, default: int, *, dest: str = "loader_workers",
                       **kwargs) -> None:
    parser.add_argument("--loader-workers", type=non_negative_int, metavar="N", default=default, dest=dest,
                        help="DataLoader worker processes (0: load in this process)", **kwargs)


def check_device(device: str, flag: str = "--device") -> None:
    """ConfigError unless `device` is auto, cpu, or a CUDA device torch sees (cuda, cuda:N with N < its count).

    Run before any work; imports torch only for a cuda device.
    """
    import re

    text = str(device).strip()
    if text in ("auto", "cpu"):
        return
    match = re.fullmatch(r"cuda(?::(\d+))?", text)
    if match is None:
        raise ConfigError(f"{flag} must be auto, cpu, cuda or cuda:N, got {device!r}")
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise ConfigError(f"{flag} {text}: CUDA is not available (torch sees no GPU); use --device cpu or auto")
    if match.group(1) is not None and int(match.group(1)) >= count:
        raise ConfigError(f"{flag} {text}: there is no such GPU; torch sees {count} "
                          f"(cuda:0{f' to cuda:{count - 1}' if count > 1 else ''})")


# -- value types: a bad value is argparse's error, with the command's usage --------------------------
def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def workers_count(text: str) -> int | None:
    """'auto' -> None (the command's rule, docs/cli.md); otherwise a count of at least 1."""
    return None if str(text).strip().lower() == "auto" else positive_int(text)


def parse_range(text: str, flag: str, example: str) -> tuple[float, float]:
    """'A:B' -> (A, B) and one number 'A' -> (A, A), both finite; else one ConfigError naming `flag`.

    Example:
        >>> parse_range("30:120", "--seconds", "seconds, e.g. 30:120"), parse_range("0.5", "--levels", "0:1")
        ((30.0, 120.0), (0.5, 0.5))
    """
    import math

    from dqi.errors import ConfigError

    parts = str(text).split(":")
    try:
        values = [float(part) for part in parts]
    except ValueError:
        values = []
    if len(values) == 1:
        values *= 2
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{flag} must be A:B ({example}) or one number, got {text!r}")
    return values[0], values[1]


def _int(text: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
