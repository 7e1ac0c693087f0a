"""`dqi train`: fit SPA-NET or an IQA baseline to the DQI labels of a dataset (paper section "SPA-NET").

The recipe (`--recipe`, `dqi.training.recipe.RECIPES`) gives the defaults of the training settings;
the paper's, the default: Adam, 50 epochs, batch 16, the learning rate a cosine from 2e-5 down to
1e-6 over the run; `authors` adds the released code's weight decay, flip, dropout, clipping at 100 and
best-by-validation-loss; `fast` is for a CPU. The cosine is stepped once per optimizer step, from `lr`
at the first step (after any warm-up) to `lr_min` at the last; the authors' released code re-created
its scheduler every epoch with `eta_min` equal to the base rate, so its rate never moved.

A run folder holds `config.yaml`, `split.csv` (train / val / test by frame), `metrics.csv` (one row
per epoch), `last.pt` (weights, optimizer, scheduler, RNG states, epoch, model and train config) and
`best.pt` (highest validation SRCC, or lowest validation loss: `best_by`), and `summary.json` at the
end; the test frames are left for `dqi eval`. A rerun continues from `last.pt` (`--restart` starts
over); the data order of each epoch (and its flips) is drawn from `seed` and the epoch number alone,
so a resumed run ends with the same weights as one that was never stopped.

Under `torchrun` the same command trains with DistributedDataParallel (`dqi.training.distributed`; notes in
docs/training.md): `batch_size` is the global batch, split evenly over the ranks.

The module holds the command line; `TrainConfig` is `dqi.training.config`'s, the loop
`dqi.training.trainer.Trainer`, both re-exported here with the recipe's functions
(`dqi.training.recipe`: `cosine_lr`, `lds_weights`, `target_scale`) and `resolve_device`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from dqi._util.arguments import HelpFormatter, add_config_arguments, add_labels, add_restart, given
from dqi.registry import model_help, predictor_help
from dqi.training.config import TrainConfig, read_config_file
from dqi.training.distributed import resolve_device
from dqi.training.recipe import cosine_lr, lds_weights, target_scale
from dqi.training.trainer import Trainer

__all__ = ["TrainConfig", "Trainer", "train", "cosine_lr", "lds_weights", "target_scale", "resolve_device",
           "add_training_arguments", "config_from_args", "clear_run", "run_summary", "add_arguments", "run"]


def train(config: TrainConfig) -> Path:
    """Train one run (see `TrainConfig`); returns the run folder. Works alone and under torchrun.

    A closed-form model (`dqi.training.closed_form`: saliency, online-dqi, confidence,
    detection-summary) is fitted instead; the hybrid (`dqi.models.hybrid`) is trained like any network,
    its saliency line fitted first (`dqi.training.hybrid`).
    """
    from dqi.registry import get_predictor

    if get_predictor(config.model).family == "closed-form":
        from dqi.training.closed_form import fit_closed_form

        return fit_closed_form(config)
    with Trainer(config) as trainer:
        return trainer.run()


# -- command line -------------------------------------------------------------------------------------
# `--model`'s help line: the predictors of `dqi.registry` that `dqi train` fits
MODEL_HELP = model_help()


def add_training_arguments(parser: argparse.ArgumentParser, *, position_encoding_flag: bool = True) -> None:
    """The flags shared by `dqi train` and `dqi ablate`, one per `TrainConfig` field with a help line.

    Their defaults are TrainConfig's (a recipe field's None: the recipe's); `config_from_args` lays only the
    flags given over a --config YAML. `position_encoding_flag`: False leaves out --no-position-encoding
    (ablate sets the encoding itself).
    """
    add_labels(parser)
    add_config_arguments(parser, TrainConfig, skip=() if position_encoding_flag else ("position_encoding",),
                         help={"model": MODEL_HELP})
    parser.add_argument("--config", dest="config_file", metavar="FILE",
                        help="train config YAML (TrainConfig fields); flags given override it")


def config_from_args(args: argparse.Namespace, **fixed) -> TrainConfig:
    """TrainConfig from defaults, then `--config` YAML, then the flags given, then `fixed`."""
    values = {}
    if getattr(args, "config_file", None):
        values.update(read_config_file(args.config_file))
    names = {item.name for item in dataclasses.fields(TrainConfig)}
    flags = given(args) | {"labels", "out"}
    values.update({key: value for key, value in vars(args).items() if key in names and key in flags})
    values.update(fixed)
    return TrainConfig.from_dict(values)


# what a run folder holds (docs/training.md): removed by --restart before a run starts over
RUN_FILES = ("last.pt", "best.pt", "summary.json", "metrics.csv", "split.csv", "config.yaml", "eval.json",
             "linear.json", "features.csv")


def clear_run(out: str | os.PathLike) -> None:
    """Remove what `dqi train` wrote to the run folder `out`, so a run there starts over (`--restart`).

    Every rank calls it before the process group forms, so none can delete what another has begun to write.
    """
    for name in RUN_FILES:
        (Path(out) / name).unlink(missing_ok=True)


class _ListedHelp(argparse.RawDescriptionHelpFormatter, HelpFormatter):
    """The project's help, with the epilog's lines (the predictors, one a line) kept as they are."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog, parser.formatter_class = predictor_help(), _ListedHelp
    add_training_arguments(parser)
    parser.add_argument("--out", metavar="DIR", required=True, help="run folder, e.g. runs/NAME; a rerun resumes it")
    add_restart(parser, "remove the checkpoints and tables of the run in --out")


def run(args: argparse.Namespace) -> int:
    from dqi._util.arguments import check_device
    from dqi._util.files import check_output

    check_device(args.device)
    check_output(args.out, "dir")
    if args.restart:
        clear_run(args.out)
    out = train(config_from_args(args, resume=True))
    for line in run_summary(out):
        print(line, file=sys.stderr if line.startswith("warning") else sys.stdout)
    return 0


#: A validation SRCC this far below the train frames' is reported as overfitting (issue 38: detection-summary
#: on 60 frames fitted train SRCC 0.7, validation 0.19).
OVERFIT_GAP = 0.25


def run_summary(out: str | os.PathLike) -> list[str]:
    """What `dqi train` prints at the end, from the run folder `out` (its summary.json and metrics.csv): the
    split sizes, the validation metrics, the files written, and a warning line where the validation SRCC lies
    `OVERFIT_GAP` or more below the train frames' (closed forms score their train frames; a network's are not)."""
    import json

    import pandas as pd

    from dqi.metrics import METRIC_NAMES

    out = Path(out)
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    target = summary.get("target") or summary.get("train_config", {}).get("target") or "dqi"
    lines = [f"trained {summary['model']} on {target}: {summary['n_train']} train, {summary['n_val']} validation, "
             f"{summary['n_test']} test frames"
             + (f" (left for `dqi eval --run {out}`)" if summary["n_test"] else "")]
    val = summary.get("best_val") or {}
    if val:
        where = f" (best epoch {summary['best_epoch']})" if "best_epoch" in summary else ""
        lines.append(f"validation{where}: " + "  ".join(f"{name} {val[name]:.3f}" for name in METRIC_NAMES
                                                         if name in val))
    files = sorted(path.name for path in out.iterdir() if path.is_file() and not path.name.startswith("."))
    lines.append(f"wrote {out}/: {', '.join(files)}")
    metrics = out / "metrics.csv"
    if val and metrics.is_file():
        table = pd.read_csv(metrics)
        if "split" in table.columns and (table["split"] == "train").any():
            train_srcc = float(table.loc[table["split"] == "train", "srcc"].iloc[0])
            if train_srcc - val["srcc"] >= OVERFIT_GAP:
                lines.append(f"warning: validation SRCC {val['srcc']:.3f} is far below the train frames' "
                             f"{train_srcc:.3f}: the model overfits its {summary['n_train']} train frames; label "
                             "more frames or fit a smaller model (--model confidence)")
    return lines
