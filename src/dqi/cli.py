"""The `dqi` command line: one sub-command per module, imported only when it runs.

Each command module defines `add_arguments(parser)` and `run(args) -> int` (the exit status); `run` is a
thin layer over a Python function that `dqi demo` and users call directly. The grammar every command
follows (`--dataset SPEC`, `--labels FILE`, `--run PATH`, `--out FILE|DIR`, `--restart`, ...) is
docs/cli.md, built from `dqi._util.arguments`. Importing lazily keeps `dqi --help` fast and lets
`dqi monitor --run model.onnx` run without torch.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import signal
import sys

from dqi._util.arguments import HelpFormatter, Parser
from dqi.errors import DQIError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "label": ("dqi.quality.labeling", "compute per-frame DQI labels from a dataset and detections"),
    "detect": ("dqi.detectors.command", "run a detector over a dataset and write its detections"),
    "synth": ("dqi.synth.command", "generate a synthetic KITTI-layout driving dataset"),
    "train-detector": ("dqi.detectors.default.training", "train the default detector on synthetic scenes"),
    "train": ("dqi.training.train", "train SPA-NET or an IQA baseline on DQI labels"),
    "eval": ("dqi.training.evaluate", "evaluate a trained run on DQI labels"),
    "ablate": ("dqi.experiments.ablate", "run the paper's ablations (superpixels, position encoding)"),
    "predict": ("dqi.inference.predict", "predict DQI for images, folders, globs or videos"),
    "export": ("dqi.models.export", "export a trained run to ONNX"),
    "augment": ("dqi.studies.augment", "write a copy of a dataset with a fraction of frames degraded by artifacts"),
    "artifacts": ("dqi.studies.artifact_study", "DQI trend under synthetic artifacts (paper Fig. 15-17)"),
    "stats": ("dqi.studies.stats", "DQI distribution per dataset and attribute (paper Fig. 12-14)"),
    "show": ("dqi.studies.show", "image grids with saliency, boxes and DQI (paper Fig. 9-11)"),
    "validate": ("dqi.studies.validate", "how well DQI tracks per-frame detection accuracy"),
    "report": ("dqi.report.html", "write a self-contained HTML report of runs and studies"),
    "demo": ("dqi.demo", "run the whole pipeline on the built-in synthetic world"),
    "assess": ("dqi.experiments.command", "the self-assessment benchmark: do predictors flag the detector's failures?"),
    "monitor": ("dqi.monitor.command", "score a live video stream and raise alarms"),
    "operating-points": ("dqi.monitor.operating_points", "ROC and thresholds for a DQI monitor"),
}


class _Parser(Parser):
    def error(self, message: str):  # noqa: D401 - argparse hook
        if "invalid choice" in message and self.prog.split()[-1] == "dqi":
            word = message.split("'")[1] if "'" in message else ""
            close = difflib.get_close_matches(word, list(COMMANDS), n=3)
            if close:
                message += f" (did you mean {', '.join(close)}?)"
        super().error(message)


def version() -> str:
    """dqi's version: the installed distribution's (package metadata), else `dqi.__version__` (a source tree)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("dqi")
    except PackageNotFoundError:
        import dqi

        return getattr(dqi, "__version__", "unknown")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; with `only`, import just that command's module (`dqi ONLY ...` then parses)."""
    parser = _Parser(prog="dqi", description="Detection Quality Index toolkit", formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"dqi {version()}", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in COMMANDS.items():
        # strict: an unknown flag is an error of the sub-command, shown with its usage
        command = sub.add_parser(name, help=help_text, description=help_text, formatter_class=HelpFormatter,
                                 strict=True)
        if name == only:
            _add_command(command, module_name)
    return parser


def command_parser(name: str) -> argparse.ArgumentParser:
    """The parser of one sub-command, `prog` "dqi NAME", as `main` parses `dqi NAME ...` with it."""
    module_name, help_text = COMMANDS[name]
    parser = _Parser(prog=f"dqi {name}", description=help_text, formatter_class=HelpFormatter, strict=True)
    _add_command(parser, module_name)
    return parser


def _add_command(parser: argparse.ArgumentParser, module_name: str) -> None:
    module = importlib.import_module(module_name)
    module.add_arguments(parser)
    parser.set_defaults(_run=module.run)


def command_line(name: str, options: dict) -> str:
    """The shell line `dqi NAME ...` that parses to `options` (dest -> value; None and False are left out).

    Built from the command's own parser, so a line written for a user to replay (`dqi demo`'s
    commands.txt) uses the flags as they are spelled now; a dest the parser lacks is an error here.
    """
    import shlex

    parser = command_parser(name)
    flags = {action.dest: action for action in parser._actions
             if action.option_strings and action.help is not argparse.SUPPRESS}
    positionals = {action.dest: action for action in parser._actions
                   if not action.option_strings and action.help is not argparse.SUPPRESS}
    words, tail = ["dqi", name], []
    for dest, value in options.items():
        if value is None or value is False:
            continue
        action = flags.get(dest) or positionals.get(dest)
        if action is None:
            raise KeyError(f"dqi {name} has no option with dest {dest!r}")
        values = [str(v) for v in value] if isinstance(value, list | tuple) else [str(value)]
        if not action.option_strings:
            tail.extend(values)
        elif action.nargs == 0:
            words.append(action.option_strings[0])
        elif isinstance(action, argparse._AppendAction):  # repeated: --predictions A --predictions B
            words.extend(word for v in values for word in (action.option_strings[0], v))
        else:
            words.extend([action.option_strings[0], *values])
    return " ".join(shlex.quote(word) for word in [*words, *tail])


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so it stops as after Ctrl-C: finished work kept, resumable."""


def _terminate(signum, frame) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    """Run `dqi ARGV...`; returns the exit status (2 for a bad flag, after argparse printed the usage)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and not argv[0].startswith("-") else None
    try:
        if command in COMMANDS:
            parser = command_parser(command)
            args = parser.parse_args(argv[1:])
        else:
            parser = build_parser()
            args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse's: --help, or a bad flag with the usage printed
        return exit_.code if isinstance(exit_.code, int) else 2
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0 if command is None else 2
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # not when embedded in a program that set its own
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args._run(args) or 0)
    except DQIError as error:
        print(f"dqi {command}: error: {error}", file=sys.stderr)
        return 2
    except Terminated:
        print(f"dqi {command}: terminated (SIGTERM); finished work is kept, run again to resume", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"dqi {command}: interrupted; finished work is kept, run again to resume", file=sys.stderr)
        return 130
    finally:
        from dqi._util.files import release_outputs

        release_outputs()  # the output locks the command took (`dqi._util.files.check_output`)


if __name__ == "__main__":
    sys.exit(main())
