"""The one CLI grammar (docs/cli.md), held on every sub-command's parser: a command that breaks it fails here."""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from dqi._util.arguments import HelpFormatter, workers_count
from dqi.cli import COMMANDS, build_parser, command_line, command_parser, main

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
# spellings of the old dialects: they may live on as hidden aliases, never as visible flags
BANNED = {"--batch", "--overwrite", "--resume", "--pred", "--artifact", "--max-frames", "--format"}
METAVARS = {"--dataset": {"SPEC"}, "--labels": {"FILE"}, "--detections": {"PATH"}, "--predictions": {"FILE"},
            "--run": {"PATH", "DIR"}, "--out": {"FILE", "DIR"}, "--model": {"NAME"}, "--detector": {"SPEC"},
            "--batch-size": {"N"}, "--workers": {"N"}, "--loader-workers": {"N"}, "--limit": {"N"},
            "--device": {"DEVICE"}}
POSITIONALS = {"input", "source", "folders"}  # raw media and folders, as they come (rule 1)
POOLING = {"stats", "show", "validate"}  # --labels FILE [FILE ...]


def _parsers() -> dict[str, argparse.ArgumentParser]:
    return {name: command_parser(name) for name in COMMANDS}


PARSERS = _parsers()


def _visible(parser):
    return [a for a in parser._actions if a.help is not argparse.SUPPRESS and not isinstance(a, argparse._HelpAction)]


def _option(parser, flag):
    return parser._option_string_actions.get(flag)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_follows_the_grammar(name):
    parser = PARSERS[name]
    assert issubclass(parser.formatter_class, argparse.ArgumentDefaultsHelpFormatter)
    formatter = HelpFormatter(prog=parser.prog)
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        where = f"dqi {name} {'/'.join(action.option_strings) or action.dest}"
        if action.help is argparse.SUPPRESS:  # an old spelling: warns and works (dqi._util.arguments)
            assert type(action).__name__ in ("_Deprecated", "_LegacyPositional"), where
            continue
        assert isinstance(action.help, str) and action.help.strip(), f"{where} has no help"
        if not action.option_strings:
            assert action.dest in POSITIONALS and action.metavar and action.metavar.isupper(), where
            continue
        assert not set(action.option_strings) & BANNED, f"{where}: an old spelling is visible"
        if action.nargs != 0 and action.choices is None:
            assert action.metavar, f"{where} needs an explicit metavar"
            if action.type is int or getattr(action.type, "__name__", "") in ("positive_int", "non_negative_int"):
                assert action.metavar == "N", where
            if action.type is float:
                assert action.metavar == "X", where
        for flag in action.option_strings:
            if flag in METAVARS:
                assert action.metavar in METAVARS[flag], f"{where}: metavar {action.metavar}"
        shown = action.default not in (None, False, argparse.SUPPRESS) and action.nargs != 0 and not action.required
        if shown:  # the formatter shows the default; a help string that types it too would drift
            assert not re.search(r"[(;,] ?default\b", action.help), f"{where}: default typed into the help"
            assert "%(default)" in formatter._get_help_string(action), where
    flags = {flag for action in _visible(parser) for flag in action.option_strings}
    if "--model" in flags:
        assert name in ("train", "ablate"), "--model is an architecture; a trained model is --run"
    if "--workers" in flags:
        workers = _option(parser, "--workers")
        assert workers.type is workers_count and workers.default == "auto" and workers_count("auto") is None
    if "--device" in flags:
        assert parser.get_default("device") == "auto"
    if "--limit" in flags:
        assert _option(parser, "--limit").help.startswith("use only the first N")
    if "--labels" in flags:
        assert _option(parser, "--labels").nargs == ("+" if name in POOLING else None)
    if "--restart" in flags:
        assert _option(parser, "--restart").nargs == 0


def _table() -> dict[str, tuple[str, str, str]]:
    rows = {}
    for line in DOC.read_text().splitlines():
        match = re.match(r"\| `dqi ([a-z-]+)` \|(.*)\|(.*)\|(.*)\|$", line)
        if match:
            rows[match.group(1)] = match.group(2, 3, 4)
    return rows


def test_docs_table_is_what_the_parsers_do():
    table = _table()
    assert set(table) == set(COMMANDS), "docs/cli.md lists every command"
    for name, (reads, writes, resumes) in table.items():
        parser = PARSERS[name]
        for cell in (reads, writes):
            for flag, metavar, many in re.findall(r"`(--[a-z-]+) ([A-Z]+)( \[[A-Z]+ \.\.\.\])?`", cell):
                action = _option(parser, flag)
                assert action is not None and action.metavar == metavar, f"dqi {name} {flag} {metavar}"
                assert (action.nargs == "+") == bool(many), f"dqi {name} {flag}"
            for metavar in re.findall(r"`([A-Z]+)(?: \[[A-Z]+ \.\.\.\])?`", cell):
                assert metavar in [a.metavar for a in _visible(parser) if not a.option_strings], (name, metavar)
        assert ("`--restart`" in resumes) == ("--restart" in parser._option_string_actions), name


def test_an_unknown_flag_prints_the_sub_commands_usage(capsys):
    argv = ["detect", "--dataset", "kitti:data", "--bogus"]
    assert main(argv) == 2
    with pytest.raises(SystemExit) as exit_:
        build_parser("detect").parse_args(argv)
    assert exit_.value.code == 2
    for err in capsys.readouterr().err.split("usage: ")[1:]:
        assert err.startswith("dqi detect") and "dqi detect: error: unrecognized arguments: --bogus" in err


@pytest.mark.parametrize("name, argv, expected, warnings", [
    ("eval", ["runs/x", "--labels", "l.parquet", "--batch", "4", "--workers", "1"],
     {"run": "runs/x", "batch_size": 4, "loader_workers": 1}, 3),
    ("stats", ["a.parquet", "b.parquet", "--out", "o"], {"labels": ["a.parquet", "b.parquet"]}, 1),
    ("synth", ["world", "--n", "3"], {"out": "world", "n": 3}, 1),
    ("predict", ["runs/x", "images", "--out", "p.csv", "--batch", "2"], {"run": "runs/x", "input": "images",
                                                                        "batch_size": 2}, 2),
    ("monitor", ["m.onnx", "drive.avi", "--max-frames", "5"], {"run": "m.onnx", "source": "drive.avi", "limit": 5}, 2),
    ("operating-points", ["l.parquet", "--pred", "p.csv", "--bad", "f1<0.5", "--out", "o", "--compare", "b=b.csv"],
     {"labels": "l.parquet", "predictions": ["p.csv", "b=b.csv"]}, 3),
    ("label", ["--dataset", "kitti:d", "--detections", "d.json", "--out", "l.parquet", "--overwrite"],
     {"restart": True}, 1),
    ("train", ["--labels", "l.parquet", "--out", "r", "--resume", "--workers", "0"],
     {"workers": 0, "restart": False}, 2),
    ("artifacts", ["--dataset", "kitti:d", "--out", "o", "--artifact", "fog", "--model", "r"],
     {"artifacts": "fog", "run": "r"}, 2),
    ("detect", ["--dataset", "kitti:d", "--out", "dets", "--format", "kitti"], {"format": "kitti", "out": "dets"}, 1),
])
def test_old_spellings_still_work_and_say_so_once(name, argv, expected, warnings, capsys):
    args = command_parser(name).parse_args(argv)
    for dest, value in expected.items():
        assert getattr(args, dest) == value, dest
    err = capsys.readouterr().err.splitlines()
    assert len(err) == warnings and all("is deprecated and goes in the next release" in line for line in err), err


def test_a_required_flag_is_required_also_where_an_old_positional_may_stand_for_it(capsys):
    with pytest.raises(SystemExit):
        command_parser("eval").parse_args(["--labels", "l.parquet"])
    err = capsys.readouterr().err
    assert "the following arguments are required: --run" in err and "usage: dqi eval [-h] --run DIR" in err
    with pytest.raises(SystemExit):
        command_parser("eval").parse_args(["runs/a", "--run", "runs/b", "--labels", "l.parquet"])
    assert "give --run once" in capsys.readouterr().err


def test_detect_format_kitti_still_writes_the_kitti_folder(tmp_path, capsys):
    """The old `--format kitti --out DIR` is `--kitti-out DIR`, end to end (a file: detector, no model)."""
    from tests.helpers import write_dataset

    root, results, _ = write_dataset(tmp_path / "kitti", n=2)
    out = tmp_path / "dets"
    assert main(["detect", "--dataset", f"kitti:{root}", "--detector", f"file:{results}", "--out", str(out),
                 "--format", "kitti"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["000000.txt", "000001.txt"]
    assert "--format is deprecated" in capsys.readouterr().err


def test_command_line_parses_back_to_its_options():
    options = {"dataset": "kitti:data/a b", "detections": "d.json", "out": "l.parquet", "workers": 2,
               "no_progress": True, "class_agnostic": False, "json_path": None}
    line = command_line("label", options)
    assert line.startswith("dqi label --dataset 'kitti:data/a b'") and "--class-agnostic" not in line
    args = build_parser("label").parse_args(shlex.split(line)[1:])
    assert {key: getattr(args, key) for key in options} == options
    assert command_line("report", {"folders": ["a", "b"], "out": "r.html"}) == "dqi report --out r.html a b"
    with pytest.raises(KeyError, match="no option with dest 'batch'"):
        command_line("detect", {"batch": 4})


def test_unknown_command_suggests_close_match(capsys):
    assert main(["lable"]) == 2
    assert "did you mean label" in capsys.readouterr().err
    assert main(["label", "--help"]) == 0 and "usage: dqi label" in capsys.readouterr().out


def test_help_lists_every_command_without_importing_torch():
    code = "import sys; from dqi.cli import main; main(['--help']); assert 'torch' not in sys.modules"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "label" in result.stdout and "monitor" in result.stdout
