"""`dqi assess`: the self-assessment benchmark (docs/self_assessment.md) and the studies over its run folder.

    nice -n 15 dqi assess --out runs/selfassess                    # the benchmark; a rerun resumes it
    nice -n 5 dqi assess --out /tmp/sa-quick --quick               # a tiny world: a smoke test, figures mean nothing
    dqi assess --out runs/selfassess --keep benchmarks/results/NAME          # what a repository keeps of a run
    dqi assess --rescore benchmarks/results/self_assessment             # a kept folder's tables, made again
    dqi assess --out runs/selfassess --ceiling          # or --failure-kinds, --flip [--second SPEC], --paired
    dqi assess --out benchmarks/results/self_assessment --table2        # the paper's Table 2 rows, printed

Without a mode flag the command runs (or resumes) the benchmark into --out (`dqi.experiments.assess`). A
mode flag is one action over an existing folder instead, and the modes exclude each other: --out names the
run folder the studies read and write into (each adds its folder to it, `RunLayout`), so a study runs after
the benchmark, on its world, as often as wanted. The world's flags (--train-frames, --seed, ...) are the
benchmark's; a study reads --resamples, --seed, --detector, --device and its own flags.
The paper's Table 2 is not a run of its own: it is the target_fit.csv view of the benchmark's rows
(`dqi.experiments.scoring.TABLE2`), on the same frames, split and recipe as every other predictor.

The flags of the benchmark are `Settings`' fields (`dqi._util.arguments.add_config_arguments`: one field, one
flag, its help beside it); `--quick` changes the defaults of those in `QUICK`, and a flag given wins over both.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from dqi._util.arguments import add_config_arguments, add_restart, add_workers, config_values, given, positive_int
from dqi.errors import ConfigError, DataError
from dqi.experiments.paired import parse_pair
from dqi.experiments.settings import QUICK, Settings

__all__ = ["add_arguments", "run", "settings_from_args"]

_MODES = ("keep", "rescore", "ceiling", "failure_kinds", "flip", "paired", "table2", "export_flagger", "drives")
# the options of one mode that have a default: mode -> option -> default (an other value needs the mode)
_MODE_DEFAULTS = {"drives": {"drive_count": 8, "drive_seconds": "30:60", "drive_clean_share": 0.4},
                  "export_flagger": {"flagger": "detection_summary_f1", "target_far": 0.05}}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    helps = {item.name: item.metadata.get("help") for item in dataclasses.fields(Settings)}
    add_config_arguments(parser, Settings, help={name: f"{helps[name]} (--quick: {value})"
                                                 for name, value in QUICK.items()})
    add_workers(parser, "processes of synthesis and labelling; auto: every core (with --backend ray: every CPU "
                        "of the cluster)")
    parser.add_argument("--quick", action="store_true",
                        help="a tiny world for a smoke test (the defaults marked --quick); its figures mean nothing")
    modes = parser.add_mutually_exclusive_group()
    modes.add_argument("--keep", metavar="DIR",
                       help="copy the results, test labels and test predictions of --out into DIR (no model) and "
                            "stop; a DIR holding a kept run of the same world gains --out's predictors and is "
                            "scored again")
    modes.add_argument("--rescore", metavar="DIR",
                       help="write a kept folder's results, target_fit, paired_fit and seed_sweep tables again "
                            "from its test predictions")
    modes.add_argument("--ceiling", action="store_true",
                       help="the ceiling study: classifiers of the detections and image statistics (OUT/ceiling/)")
    modes.add_argument("--failure-kinds", action="store_true",
                       help="the detector's error kinds on failing and passing frames (OUT/failure_kinds/)")
    modes.add_argument("--flip", action="store_true",
                       help="flip consistency: the detector on the mirrored frames (OUT/flip/; with --second, "
                            "OUT/second/)")
    modes.add_argument("--paired", action="store_true",
                       help="paired differences of predictors on the same frames (OUT/paired_fit.*, seed_sweep.*)")
    modes.add_argument("--table2", action="store_true",
                       help="print the paper's Table 2 rows of OUT/target_fit.csv (clean test set)")
    modes.add_argument("--export-flagger", metavar="DIR",
                       help="write --flagger's predictor of --out as DIR/flagger.onnx with DIR/flagger.json (its "
                            "threshold at --target-far on the validation frames, detector, test AUROC, commands)")
    modes.add_argument("--drives", action="store_true",
                       help="the trained predictors on drives in time (OUT/drives/): validation and test drives with "
                            "failure episodes, per-frame AUROC and the monitor tuned on the validation drives: "
                            "episodes alarmed, time to alarm, false alarms per hour")
    drive, export = _MODE_DEFAULTS["drives"], _MODE_DEFAULTS["export_flagger"]
    parser.add_argument("--drive-count", type=positive_int, metavar="N", default=drive["drive_count"],
                        help="with --drives: drives in each of the validation and test sets")
    parser.add_argument("--drive-seconds", metavar="A:B", default=drive["drive_seconds"],
                        help="with --drives: each drive's length, seconds")
    parser.add_argument("--drive-clean-share", type=float, metavar="X", default=drive["drive_clean_share"],
                        help="with --drives: the share of drives without failure episodes")
    parser.add_argument("--flagger", metavar="NAME", default=export["flagger"],
                        help="with --export-flagger: the predictor row to export (a closed form)")
    parser.add_argument("--target-far", type=float, metavar="X", default=export["target_far"],
                        help="with --export-flagger: the false-alarm rate of its threshold on validation frames")
    parser.add_argument("--second", metavar="SPEC",
                        help="with --flip: compare with this detector on the frame itself instead of the mirror")
    parser.add_argument("--train-limit", type=positive_int, metavar="N",
                        help="with --flip: fit on the first N training frames by id (none: all)")
    add_restart(parser, "with --flip, delete the look's journals and detect every frame again")
    parser.add_argument("--pair", action="append", type=parse_pair, metavar="A:B",
                        help="with --paired: two predictor names, repeated (none: every pair of PAIRS and the seed "
                             "sweep)")
    parser.add_argument("--target", metavar="COLUMN", default="dqi", help="with --paired: the label both follow")
    parser.add_argument("--paired-out", metavar="DIR",
                        help="with --paired: write paired_fit.* and seed_sweep.* here (none: into --out)")
    parser.add_argument("--nms-iou", type=float, metavar="X", default=0.5,
                        help="with --failure-kinds: IoU of the class-agnostic NMS (the yolov4 preset's)")


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The flags' values, QUICK's instead of the defaults with --quick (a flag given wins)."""
    values = config_values(args, Settings)
    if args.quick:
        values |= {name: value for name, value in QUICK.items() if name not in given(args)}
    return Settings(**values)


def _check_flags(args: argparse.Namespace) -> None:
    for flags, mode in ((("second", "train_limit", "restart"), "flip"), (("pair", "paired_out"), "paired")):
        for name in flags:
            if getattr(args, name) not in (None, False) and not getattr(args, mode):
                raise ConfigError(f"--{name.replace('_', '-')} is an option of --{mode}")
    for mode, defaults in _MODE_DEFAULTS.items():
        for name, default in defaults.items():
            if getattr(args, name) != default and getattr(args, mode) in (None, False):
                raise ConfigError(f"--{name.replace('_', '-')} is an option of --{mode.replace('_', '-')}")
    if args.train_limit is not None and args.train_limit < 10:
        raise ConfigError(f"--train-limit must be >= 10, got {args.train_limit}")


def _study(args: argparse.Namespace, settings: Settings, out: Path) -> None:
    """The one study of the mode flag given, over the run folder `out`."""
    from dqi.experiments import ceiling, failure_kinds, flip, paired

    if args.paired:
        if not (out / "data").is_dir():
            raise DataError(f"--out {out}: no data/ folder; is it a `dqi assess` folder?")
        from dqi._util.files import check_output

        into = out if args.paired_out is None else check_output(args.paired_out, "dir", flag="--paired-out")
        table = paired.compare(out, args.pair or paired.PAIRS, target=args.target, resamples=settings.resamples,
                               seed=settings.seed, out=into)
        if len(table):
            print(paired.markdown(table))
        if not args.pair and len(paired.seed_sweep(out, target=args.target, out=into)):
            md = into / "seed_sweep.md"
            print(f"[paired] over training seeds: {md}\n{md.read_text()}", end="")
        return
    if args.drives:
        from dqi.experiments import drives

        if not 0.0 <= args.drive_clean_share <= 1.0:
            raise ConfigError(f"--drive-clean-share must be in [0, 1], got {args.drive_clean_share}")
        drives.study(settings, drives=args.drive_count, seconds=args.drive_seconds,
                     clean_share=args.drive_clean_share)
        return
    missing = (failure_kinds if args.failure_kinds else ceiling).missing_inputs(out)
    if missing:
        raise DataError(missing)
    if args.ceiling:
        ceiling.study(out, resamples=settings.resamples, seed=settings.seed)
    elif args.failure_kinds:
        failure_kinds.study(out, nms_iou=args.nms_iou)
    else:
        from dqi.detectors import create_detector, detector_device

        spec = args.second or settings.detector
        detector = create_detector(spec, device=detector_device(spec, settings.device), preset=flip.PRESET)
        flip.study(out, detector, resamples=settings.resamples, seed=settings.seed, limit=args.train_limit,
                   mirror=args.second is None, restart=args.restart)


def run(args: argparse.Namespace) -> int:
    import platform
    import sys

    from dqi._util.arguments import check_device
    from dqi._util.files import check_output

    _check_flags(args)
    settings = settings_from_args(args)
    check_device(settings.device)
    if args.rescore is not None:
        from dqi.experiments.keep import rescore

        folder = check_output(args.rescore, "dir", flag="--rescore")
        written = rescore(folder, resamples=settings.resamples)
        print(f"[assess] rescored {args.rescore}: {', '.join(path.name for path in written)}", flush=True)
        return 0
    out = Path(settings.out)
    if args.keep is not None:
        from dqi.experiments.keep import keep

        keep(out, check_output(args.keep, "dir", flag="--keep"), settings)
        return 0
    if args.export_flagger is not None:
        from dqi.experiments.flagger import export_flagger

        if not 0.0 < args.target_far < 1.0:
            raise ConfigError(f"--target-far must be in (0, 1), got {args.target_far}")
        folder = check_output(args.export_flagger, "dir", flag="--export-flagger")
        onnx, manifest = export_flagger(out, folder, args.flagger, target_far=args.target_far)
        print(f"[assess] wrote {onnx} and {manifest}", flush=True)
        return 0
    if args.table2:
        from dqi.experiments.layout import RunLayout
        from dqi.experiments.scoring import table2

        layout = RunLayout(out)
        if not layout.target_fit.is_file():
            raise DataError(f"--table2: {layout.target_fit} is missing: run `dqi assess --out {out}` first")
        print(table2(layout))
        return 0
    check_output(out, "dir")
    if any(getattr(args, mode) for mode in _MODES):
        _study(args, settings, out)
        return 0
    from dqi.experiments.assess import run as run_benchmark

    print(f"[assess] {platform.machine()}, python {sys.version.split()[0]}; {settings}", flush=True)
    return run_benchmark(settings)
