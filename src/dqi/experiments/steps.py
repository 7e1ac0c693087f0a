"""The work of a `dqi` command from its options (argparse dests -> values), as `Stages.run(command=...)` calls it.

Each function does in this process what the command line `dqi.cli.command_line(NAME, options)` does, and
raises a `DQIError` where the command would fail, so a stage's line and its work come from one mapping.
"""

from __future__ import annotations

from pathlib import Path

from dqi.errors import DQIError

__all__ = ["augment", "detect", "evaluate", "label", "synth"]


def synth(options: dict) -> None:
    """`dqi synth`: out, n, seed, size, workers (None: every core); with drive (`--drive`), n drives of seconds
    ("A:B") with clean_share of them clean."""
    from dqi._util.images import parse_size
    from dqi._util.parallel import default_workers

    size, workers = parse_size(options["size"]), options["workers"] or default_workers()
    if options.get("drive"):
        from dqi._util.arguments import parse_range
        from dqi.synth.drive import DriveSettings, generate_drives

        seconds = parse_range(options["seconds"], "--seconds", "seconds, e.g. 30:120")
        settings = DriveSettings(seed=options["seed"], size=size, seconds=seconds,
                                 clean_share=options["clean_share"])
        generate_drives(options["out"], options["n"], settings, workers=workers, progress=False)
        return
    from dqi.synth import generate

    generate(options["out"], options["n"], options["seed"], size=size, workers=workers, progress=False)


def detect(options: dict) -> None:
    """`dqi detect`: the options are `dqi.detectors.command.detect_dataset`'s keywords."""
    from dqi.detectors.command import detect_dataset

    result = detect_dataset(**options)
    if result.failed:
        raise DQIError(f"{result.failed} frames could not be read; see {result.errors_path}")


def label(options: dict) -> None:
    """`dqi label`: dataset, detections, out, workers, no_progress (and backend, ray_address)."""
    from dqi.quality.labeling import label_dataset

    result = label_dataset(options["dataset"], options["detections"], options["out"], workers=options["workers"],
                           backend=options.get("backend") or "local", ray_address=options.get("ray_address"),
                           progress=not options["no_progress"])
    if result.errors:
        raise DQIError(f"{len(result.errors)} frames could not be labelled; see {result.errors_path}")


def augment(options: dict) -> None:
    """`dqi augment`: dataset, out, artifacts (comma list), levels, fraction, seed, no_progress."""
    from dqi.studies import split_names
    from dqi.studies.augment import AugmentSettings, augment_dataset, parse_levels

    settings = AugmentSettings(tuple(split_names(options["artifacts"])), parse_levels(options["levels"]),
                               options["fraction"], options["seed"])
    summary = augment_dataset(options["dataset"], options["out"], settings, progress=not options["no_progress"])
    if summary["errors"]:
        raise DQIError(f"{len(summary['errors'])} frames could not be augmented; see {options['out']}/augment.json")


def evaluate(options: dict) -> None:
    """`dqi eval`: run, labels, out (None: RUN/eval.json) and the given ones of split, predictions, detections,
    dataset, batch_size, loader_workers, device, checkpoint."""
    from dqi.training.evaluate import write_eval

    options = dict(options)
    run, labels, out = options.pop("run"), options.pop("labels"), options.pop("out", None)
    if "loader_workers" in options:
        options["workers"] = options.pop("loader_workers")
    write_eval(run, labels, Path(out) if out else None, **options)
