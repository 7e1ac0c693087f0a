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
from pathlib import Path

from dqi._util.arguments import (
    GivenAction,
    add_labels,
    add_restart,
    deprecated,
    given,
    non_negative_int,
    positive_int,
)
from dqi.training.config import RECIPE_FIELDS, TrainConfig, read_config_file
from dqi.training.distributed import resolve_device
from dqi.training.recipe import BEST_BY, OPTIMIZERS, RECIPES, cosine_lr, lds_weights, target_scale
from dqi.training.trainer import Trainer

__all__ = ["TrainConfig", "Trainer", "train", "cosine_lr", "lds_weights", "target_scale", "resolve_device",
           "add_training_arguments", "config_from_args", "clear_run", "add_arguments", "run"]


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
def add_training_arguments(parser: argparse.ArgumentParser, *, position_encoding_flag: bool = True) -> None:
    """The flags shared by `dqi train` and `dqi ablate`; their defaults are TrainConfig's (see `config_from_args`)."""
    defaults = TrainConfig()

    def add(flag: str, *, dest: str | None = None, switch: bool | None = None, **kwargs) -> None:
        # GivenAction: `config_from_args` lays only the flags given over a --config YAML
        dest = dest or flag.lstrip("-").replace("-", "_")
        if switch is not None:
            kwargs.update(nargs=0, const=switch)
        default = None if dest in RECIPE_FIELDS else getattr(defaults, dest, None)  # the recipe's, unless given
        parser.add_argument(flag, dest=dest, action=GivenAction, default=default, **kwargs)

    add_labels(parser)
    add("--model", metavar="NAME", help="architecture: spanet, vit, hyperiqa, dbcnn or tres; hybrid (the exact "
                                        "saliency line plus a network, --base); or a closed-form model (no "
                                        "network): saliency, online-dqi, confidence, detection-summary")
    add("--base", metavar="NAME", choices=["spanet", "vit"], help="hybrid: the network beside the saliency line")
    add("--saliency", metavar="WAY", choices=["residual", "input"],
        help="hybrid: the network learns the residual of the saliency line, or takes S in its fusion head")
    add("--inputs", metavar="NAME", choices=["image", "image+detections"],
        help="hybrid: image+detections feeds the detection summary of --detections to the fusion head")
    add("--target", metavar="COLUMN",
        help="label column to learn: dqi, or object_term, f1, recall, precision, ap50, ...")
    add("--detections", metavar="PATH", help="the detector's output on the labelled frames (`dqi detect`): needed by "
                                             "online-dqi, confidence, detection-summary and --inputs "
                                             "image+detections")
    add("--dataset", metavar="SPEC", help="the dataset the --detections file is keyed by (a COCO results file)")
    add("--preset", metavar="NAME",
        help="paper, official, small or paper+ for spanet/vit (none: paper); baselines have none")
    add("--recipe", choices=list(RECIPES), help="training recipe, the defaults of the flags whose help says "
                                                 "'the recipe's' (docs/spanet.md): paper, authors (release) or fast")
    add("--epochs", type=positive_int, metavar="N", help="epochs (none: the recipe's)")
    add("--batch-size", type=positive_int, metavar="N",
        help="global batch, split over the ranks under torchrun (none: the recipe's)")
    add("--lr", type=float, metavar="X", help="peak learning rate (none: the recipe's)")
    add("--lr-min", type=float, metavar="X", help="final learning rate of the cosine (none: the recipe's)")
    add("--optimizer", choices=list(OPTIMIZERS), help="adam or adamw (none: the recipe's)")
    add("--weight-decay", type=float, metavar="X", help="the optimizer's weight decay (none: the recipe's)")
    add("--warmup-epochs", type=float, metavar="X", help="linear learning-rate warm-up (none: the recipe's)")
    add("--flip", switch=True, help="mirror training frames left-right at random (none: the recipe's)")
    add("--no-flip", dest="flip", switch=False, help="no flipping, whatever the recipe")
    add("--best-by", choices=list(BEST_BY), help="what picks best.pt: highest val SRCC or lowest val loss (MAE) "
                                                 "(none: the recipe's)")
    add("--loss", choices=["huber", "mse"], help="loss of the regression")
    add("--huber-delta", type=float, metavar="X", help="Huber delta in DQI units")
    add("--lds", switch=True, help="label-distribution smoothing weights (released BDD100K config)")
    add("--seed", type=int, metavar="N", help="model initialisation, dropout and per-epoch data order")
    add("--grad-clip", type=float, metavar="X", help="max gradient norm, 0 = off (none: the recipe's)")
    # TrainConfig keeps the field name `workers` (config YAMLs and checkpoints use it); the flag is the grammar's
    add("--loader-workers", dest="workers", type=non_negative_int, metavar="N",
        help="DataLoader worker processes per rank (superpixels are computed there)")
    add("--val-fraction", type=float, metavar="X", help="share of the frames held out for validation (best epoch)")
    add("--test-fraction", type=float, metavar="X", help="share of the frames held out for testing (`dqi eval`)")
    add("--split-seed", type=int, metavar="N", help="seed of the train/val/test split")
    add("--device", metavar="DEVICE", help="auto (CUDA when there is a GPU, else cpu), cpu, cuda or cuda:N")
    add("--amp", switch=True, help="mixed precision (CUDA only)")
    parser.add_argument("--config", dest="config_file", metavar="FILE",
                        help="train config YAML (TrainConfig fields); flags given override it")
    add("--backbone-weights", metavar="FILE", help="local ImageNet weights for a baseline's backbone")
    add("--n-superpixels", type=non_negative_int, metavar="N",
        help="SLIC segments; 0 = no superpixel branch (none: the preset's)")
    if position_encoding_flag:
        add("--no-position-encoding", dest="position_encoding", switch=False,
            help="turn off the superpixel size/position encoding")
    add("--image-size", type=positive_int, metavar="N", help="side of the resized square input (none: the preset's)")
    add("--no-standardize-target", dest="standardize_target", switch=False,
        help="train on raw DQI values (target mean 0, std 1 in the model config) instead of standardised ones")
    deprecated(parser, "--workers", "--loader-workers")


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_training_arguments(parser)
    parser.add_argument("--out", metavar="DIR", required=True, help="run folder, e.g. runs/NAME; a rerun resumes it")
    add_restart(parser, "remove the checkpoints and tables of the run in --out")
    deprecated(parser, "--resume", "--restart", advice="a rerun resumes by default (--restart starts over)",
               dest="resume", nargs=0, const=True, apply=lambda namespace, value: None)


def run(args: argparse.Namespace) -> int:
    from dqi._util.arguments import check_device
    from dqi._util.files import check_output

    check_device(args.device)
    check_output(args.out, "dir")
    if args.restart:
        clear_run(args.out)
    train(config_from_args(args, resume=True))
    return 0
