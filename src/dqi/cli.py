"""The `dqi` command line: one sub-command per module, imported only when it runs.

Each command module defines `add_arguments(parser)` and `run(args) -> int` (the exit status).
Importing lazily keeps `dqi --help` fast and lets `dqi monitor model.onnx` run without torch.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import signal
import sys

from dqi.errors import DQIError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "label": ("dqi.quality.labeling", "compute per-frame DQI labels from a dataset and detections"),
    "detect": ("dqi.detectors.command", "run a detector over a dataset and write its detections"),
    "synth": ("dqi.synth.command", "generate a synthetic KITTI-layout driving dataset"),
    "train-detector": ("dqi.detectors.training", "train the default detector on synthetic scenes"),
    "train": ("dqi.training.train", "train SPA-NET or an IQA baseline on DQI labels"),
    "eval": ("dqi.training.evaluate", "evaluate a trained run on DQI labels"),
    "ablate": ("dqi.training.ablate", "run the paper's ablations (superpixels, position encoding)"),
    "predict": ("dqi.inference.predict", "predict DQI for images, folders, globs or videos"),
    "export": ("dqi.models.export", "export a trained run to ONNX"),
    "augment": ("dqi.studies.augment", "write a copy of a dataset with a fraction of frames degraded by artifacts"),
    "artifacts": ("dqi.studies.artifact_study", "DQI trend under synthetic artifacts (paper Fig. 15-17)"),
    "stats": ("dqi.studies.stats", "DQI distribution per dataset and attribute (paper Fig. 12-14)"),
    "show": ("dqi.studies.show", "image grids with saliency, boxes and DQI (paper Fig. 9-11)"),
    "validate": ("dqi.studies.validate", "how well DQI tracks per-frame detection accuracy"),
    "report": ("dqi.report.html", "write a self-contained HTML report of runs and studies"),
    "demo": ("dqi.demo", "run the whole pipeline on the built-in synthetic world"),
    "monitor": ("dqi.monitor.command", "score a live video stream and raise alarms"),
    "operating-points": ("dqi.monitor.operating_points", "ROC and thresholds for a DQI monitor"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse hook
        if "invalid choice" in message and self.prog.split()[-1] == "dqi":
            word = message.split("'")[1] if "'" in message else ""
            close = difflib.get_close_matches(word, list(COMMANDS), n=3)
            if close:
                message += f" (did you mean {', '.join(close)}?)"
        super().error(message)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; with `only`, import just that command's module."""
    parser = _Parser(prog="dqi", description="Detection Quality Index toolkit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module_name, help_text) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        if name == only:
            module = importlib.import_module(module_name)
            module.add_arguments(command)
            command.set_defaults(_run=module.run)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so it stops as after Ctrl-C: finished work kept, resumable."""


def _terminate(signum, frame) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and not argv[0].startswith("-") else None
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
