"""The one command-line grammar (docs/cli.md): the flags every command spells the same way.

A command's `add_arguments` takes its common flags from here (`add_dataset`, `add_labels`, `add_run`,
`add_out`, `add_restart`, `add_limit`, `add_device`, `add_batch_size`, `add_workers`,
`add_loader_workers`), so one spelling, metavar and meaning holds across commands; `Parser` and
`HelpFormatter` are what `dqi.cli` builds every parser with. Old spellings stay one release through
`deprecated` (a hidden flag) and `legacy_positional` (a hidden positional); both print one line to
stderr and then work as the new spelling. tests/test_cli.py walks every command's parser against
these rules.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from dqi.errors import ConfigError

__all__ = ["GivenAction", "HelpFormatter", "Parser", "add_batch_size", "add_dataset", "add_device", "add_labels",
           "check_device",
           "add_limit", "add_loader_workers", "add_out", "add_restart", "add_run", "add_workers", "deprecated", "given",
           "legacy_positional", "non_negative_int", "positive_int", "workers_count"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's defaults formatter, quiet where a default says nothing: None, False, required flags."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default is None or action.default is False or action.required or action.nargs == 0:
            return action.help or ""
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors name the sub-command and whose legacy positionals may stand in for a flag.

    `strict`: unknown arguments are an error of this parser (with its usage), not of the top-level one.
    """

    def __init__(self, *args, strict: bool = False, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self.strict = strict

    def parse_known_args(self, args=None, namespace=None):
        # A required flag that an old spelling may fill is checked here, after both had their chance.
        relaxed = self._relaxed = [action for action in self._actions
                                   if getattr(action, "has_old_spelling", False) and action.required]
        for action in relaxed:
            action.required = False
        try:
            namespace, extras = super().parse_known_args(args, namespace)
        finally:
            for action in relaxed:
                action.required = True
            self._relaxed = []
        positional = vars(namespace).pop("_from_positional", {})
        twice = [dest for dest, value in positional.items() if getattr(namespace, dest) != value]
        if twice:
            flag = next(a for a in self._actions if a.dest == twice[0] and a.option_strings).option_strings[0]
            self.error(f"give {flag} once, not also as a positional argument")
        missing = [action for action in relaxed if getattr(namespace, action.dest, None) in (None, [])]
        if missing:
            self.error("the following arguments are required: " + ", ".join(a.option_strings[0] for a in missing))
        if self.strict and extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras

    def _formatted(self, method, *args):
        # the usage and help printed while parsing (--help, an error) show the relaxed flags as required
        relaxed = getattr(self, "_relaxed", [])
        for action in relaxed:
            action.required = True
        try:
            return method(*args)
        finally:
            for action in relaxed:
                action.required = False

    def format_usage(self) -> str:
        return self._formatted(super().format_usage)

    def format_help(self) -> str:
        return self._formatted(super().format_help)


def _warn(parser: argparse.ArgumentParser, old: str, advice: str) -> None:
    print(f"{parser.prog}: warning: {old} is deprecated and goes in the next release; {advice}", file=sys.stderr)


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
    """The dests of the `GivenAction` flags (and their deprecated aliases) given on the command line."""
    return set(getattr(namespace, "_given", ()))


class _Deprecated(argparse.Action):
    """A hidden old spelling: one warning line, then the new flag's effect (or `apply`'s)."""

    def __init__(self, option_strings, dest, *, advice: str,
                 apply: Callable[[argparse.Namespace, Any], None] | None = None, **kwargs) -> None:
        kwargs.update(help=argparse.SUPPRESS, default=argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)
        self.advice, self.apply = advice, apply

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        _warn(parser, option_string, self.advice)
        value = self.const if self.nargs == 0 else values
        if self.apply is not None:
            self.apply(namespace, value)
        else:
            setattr(namespace, self.dest, value)
            _record_given(namespace, self.dest)


def deprecated(parser: argparse.ArgumentParser, old: str, new: str, *, advice: str | None = None,
               apply: Callable[[argparse.Namespace, Any], None] | None = None, **kwargs) -> None:
    """Keep `old` for one release as a hidden alias of the flag `new` (already added to `parser`).

    Without `apply` the alias stores into `new`'s dest, with its type, nargs and choices; `apply(namespace,
    value)` gives an alias whose meaning moved (e.g. `--resume`, now the default). `kwargs` override what is
    copied from `new` (nargs=0 for a switch); `advice` replaces the warning's "use NEW".
    """
    target = parser._option_string_actions.get(new)
    if target is not None:
        target.has_old_spelling = True  # `Parser` checks `required` after the alias had its chance
    copied = {} if target is None else {"dest": target.dest, "type": target.type, "nargs": target.nargs,
                                        "const": target.const, "choices": target.choices, "metavar": target.metavar}
    copied.update(kwargs)
    copied.setdefault("dest", old.lstrip("-").replace("-", "_"))
    parser.add_argument(old, action=_Deprecated, advice=advice or f"use {new}", apply=apply, **copied)


class _LegacyPositional(argparse.Action):
    def __init__(self, option_strings, dest, *, flag: argparse.Action, **kwargs) -> None:
        kwargs.update(help=argparse.SUPPRESS, default=argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)
        self.flag = flag

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        if values in (None, []):
            return
        if getattr(namespace, self.flag.dest, None) not in (None, []):
            parser.error(f"give {self.flag.option_strings[0]} once, not also as a positional argument")
        _warn(parser, f"a positional {self.flag.metavar}", f"use {self.flag.option_strings[0]} {self.flag.metavar}")
        setattr(namespace, self.flag.dest, values)
        # the flag given after the positional would overwrite it: `Parser` compares the two at the end
        namespace._from_positional = {**getattr(namespace, "_from_positional", {}), self.flag.dest: values}


def legacy_positional(parser: argparse.ArgumentParser, flag: str, *, nargs: str = "?") -> None:
    """Accept, for one release, the value of the flag `flag` (already added) as a positional, as it was given before.

    Add it before the command's own positionals: argparse fills an optional positional only when there
    are more positional values than the required ones take.
    """
    action = parser._option_string_actions[flag]
    action.has_old_spelling = True  # `Parser` checks `required` after the positional had its chance
    parser.add_argument(f"legacy_{action.dest}", nargs=nargs, action=_LegacyPositional, flag=action)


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


def _int(text: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
