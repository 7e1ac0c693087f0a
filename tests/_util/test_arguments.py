"""Flags generated from a settings dataclass (`dqi._util.arguments.add_config_arguments`)."""

from __future__ import annotations

import argparse
import dataclasses
import doctest
from pathlib import Path

import pytest

from dqi._util import arguments
from dqi._util.arguments import Parser, add_config_arguments, config_values, given, option, positive_int


def test_the_docstring_example_runs():
    result = doctest.testmod(arguments, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


@dataclasses.dataclass
class _Settings:
    out: Path = option(help="output folder", metavar="DIR")  # no default: a required flag
    runs: int = option(3, "repetitions", type=positive_int)
    scale: float | None = option(None, "scale (none: the data's)")
    mode: str = option("fast", "how", choices=("fast", "slow"))
    flip: bool | None = option(None, "flip frames", no_help="never flip")
    plots: bool = option(True, "draw no figures")
    quiet: bool = option(False, "say less")
    batch: int = option(4, "images per step", flag="--batch-size", type=positive_int)
    extra: dict = dataclasses.field(default_factory=dict)  # no help: no flag
    labels: str = option("a", "label file")


def _parser(**kwargs) -> tuple[Parser, list[str]]:
    parser = Parser(prog="dqi test")
    return parser, add_config_arguments(parser, _Settings, **kwargs)


def test_fields_become_typed_flags_with_their_defaults():
    parser, added = _parser(skip=("labels",), help={"quiet": "print nothing but errors"})
    assert added == ["out", "runs", "scale", "mode", "flip", "plots", "quiet", "batch"]
    flags = {flag: action for action in parser._actions for flag in action.option_strings}
    assert {"--flip", "--no-flip", "--no-plots", "--quiet", "--batch-size"} <= set(flags)
    assert not {"--plots", "--no-quiet", "--extra", "--labels", "--batch"} & set(flags)
    assert flags["--out"].required and flags["--out"].metavar == "DIR" and flags["--out"].type is Path
    assert flags["--runs"].metavar == "N" and flags["--scale"].metavar == "X" and flags["--mode"].metavar is None
    assert flags["--no-flip"].help == "never flip" and flags["--quiet"].help == "print nothing but errors"
    args = parser.parse_args(["--out", "o", "--scale", "2", "--no-flip", "--batch-size", "8"])
    assert config_values(args, _Settings) == {"out": Path("o"), "runs": 3, "scale": 2.0, "mode": "fast",
                                              "flip": False, "plots": True, "quiet": False, "batch": 8}
    assert given(args) == {"out", "scale", "flip", "batch"}
    assert _Settings(**config_values(args, _Settings)).batch == 8


@pytest.mark.parametrize("argv", [["--out", "o", "--runs", "0"], ["--out", "o", "--mode", "medium"],
                                  ["--out", "o", "--scale", "big"], ["--runs", "2"], ["--out", "o", "--batch", "2"]])
def test_bad_values_are_argparse_errors(argv, capsys):
    parser, _ = _parser()
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(argv)
    assert exit_.value.code == 2 and "usage: dqi test" in capsys.readouterr().err


def test_a_field_of_no_flag_type_must_be_skipped():
    @dataclasses.dataclass
    class Odd:
        sizes: tuple = option((1, 2), "sizes")

    with pytest.raises(TypeError, match="sizes|tuple"):
        add_config_arguments(argparse.ArgumentParser(), Odd)
    assert add_config_arguments(argparse.ArgumentParser(), Odd, skip=("sizes",)) == []


def test_train_and_ablate_take_their_flags_from_train_config():
    from dqi.cli import command_parser
    from dqi.training.config import TrainConfig

    train, ablate = command_parser("train"), command_parser("ablate")
    flagged = [item.name for item in dataclasses.fields(TrainConfig) if item.metadata.get("help")]
    for dest in [*flagged, "model"]:
        assert train.get_default(dest) == next(item.default for item in dataclasses.fields(TrainConfig)
                                               if item.name == dest), dest
    train_flags = {(flag, action.dest) for action in train._actions for flag in action.option_strings}
    ablate_flags = {(flag, action.dest) for action in ablate._actions for flag in action.option_strings}
    # ablate sets the encoding itself (its --position-encoding is Table 5's list); everything else is shared
    assert train_flags - ablate_flags == {("--no-position-encoding", "position_encoding")}
