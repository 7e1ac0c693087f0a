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
# spellings of the old dialects, removed (CHANGELOG.md): never a flag again
BANNED = {"--batch", "--overwrite", "--resume", "--pred", "--compare", "--artifact", "--max-frames", "--format"}
# visible flags per command (-h/--help and positionals not counted): a flag added or removed changes this table
# on purpose, in the same commit as docs/cli.md
FLAG_COUNTS = {"label": 19, "detect": 17, "synth": 10, "train-detector": 17, "train": 39, "eval": 11, "ablate": 41,
               "predict": 14, "export": 4, "augment": 10, "artifacts": 21, "stats": 4, "show": 6, "validate": 4,
               "report": 2, "demo": 21, "assess": 44, "monitor": 24, "operating-points": 8}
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


def test_flags_are_counted_and_none_is_hidden():
    counts = {}
    for name, parser in PARSERS.items():
        hidden = [a.option_strings or a.dest for a in parser._actions if a.help is argparse.SUPPRESS]
        assert not hidden, f"dqi {name}: hidden flags {hidden}; an old spelling goes, it is not kept (CHANGELOG.md)"
        counts[name] = sum(1 for a in _visible(parser) if a.option_strings)
        assert not parser.allow_abbrev, f"dqi {name}: a prefix of a flag must not work as the flag"
    changed = {name: (FLAG_COUNTS.get(name), counts.get(name)) for name in {*counts, *FLAG_COUNTS}
               if FLAG_COUNTS.get(name) != counts.get(name)}
    assert not changed, f"visible flags (FLAG_COUNTS, now): {changed}; a flag was added or removed: update " \
                        "FLAG_COUNTS here (and docs/cli.md)"


@pytest.mark.parametrize("name, argv", [
    ("eval", ["runs/x", "--labels", "l.parquet"]),  # a positional RUN
    ("eval", ["--run", "runs/x", "--labels", "l.parquet", "--batch", "4"]),  # also no prefix of --batch-size
    ("eval", ["--run", "runs/x", "--labels", "l.parquet", "--workers", "1"]),
    ("stats", ["a.parquet", "--out", "o"]),
    ("synth", ["world", "--n", "3"]),
    ("predict", ["runs/x", "images", "--out", "p.csv"]),
    ("monitor", ["--run", "m.onnx", "drive.avi", "--max-frames", "5"]),
    ("operating-points", ["--labels", "l.parquet", "--pred", "p.csv", "--bad", "f1<0.5", "--out", "o"]),
    ("label", ["--dataset", "kitti:d", "--detections", "d.json", "--out", "l.parquet", "--overwrite"]),
    ("train", ["--labels", "l.parquet", "--out", "r", "--resume"]),
    ("artifacts", ["--dataset", "kitti:d", "--out", "o", "--artifact", "fog"]),
    ("artifacts", ["--dataset", "kitti:d", "--out", "o", "--model", "r"]),
    ("detect", ["--dataset", "kitti:d", "--out", "dets", "--format", "kitti"]),
])
def test_removed_spellings_are_errors(name, argv, capsys):
    assert main([name, *argv]) == 2
    err = capsys.readouterr().err
    assert f"usage: dqi {name}" in err and ("unrecognized arguments" in err or "required" in err), err


def test_version_is_the_package_metadata(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"dqi {version('dqi')}"
    assert main(["--version"]) == 0 and capsys.readouterr().out.strip() == f"dqi {version('dqi')}"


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
