"""`dqi train`: fit SPA-NET or an IQA baseline to the DQI labels of a dataset (paper section "SPA-NET").

The paper's recipe: Adam, 50 epochs, batch 16, the learning rate a cosine from 2e-5 down to 1e-6
over the run. Here the cosine is stepped once per optimizer step, from `lr` at the first step to
`lr_min` at the last; the authors' released code re-created its scheduler every epoch with
`eta_min` equal to the base rate, so its rate never moved.

A run folder holds `config.yaml`, `split.csv` (train / val / test by frame), `metrics.csv` (one row
per epoch), `last.pt` (weights, optimizer, scheduler, RNG states, epoch, model and train config) and
`best.pt` (highest validation SRCC), and `summary.json` at the end; the test frames are left for
`dqi eval`. `--resume` continues from `last.pt`; the data order of each epoch is drawn from `seed`
and the epoch number alone, so a resumed run ends with the same weights as one that was never stopped.

Under `torchrun` the same command trains with DistributedDataParallel (`dqi.training.distributed`; notes in
docs/training.md): `batch_size` is the global batch, split evenly over the ranks.

The module holds the command line; `TrainConfig` is `dqi.training.config`'s, the loop
`dqi.training.trainer.Trainer`, both re-exported here with the recipe's functions
(`dqi.training.recipe`: `cosine_lr`, `lds_weights`, `target_scale`) and `resolve_device`.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
from pathlib import Path

from dqi.training.config import TrainConfig, read_config_file
from dqi.training.distributed import resolve_device
from dqi.training.recipe import cosine_lr, lds_weights, target_scale
from dqi.training.trainer import Trainer

__all__ = ["TrainConfig", "Trainer", "train", "cosine_lr", "lds_weights", "target_scale", "resolve_device",
           "add_training_arguments", "config_from_args", "add_arguments", "run"]


def train(config: TrainConfig) -> Path:
    """Train one run (see `TrainConfig`); returns the run folder. Works alone and under torchrun."""
    with Trainer(config) as trainer:
        return trainer.run()


# -- command line -------------------------------------------------------------------------------------
def add_training_arguments(parser: argparse.ArgumentParser, *, position_encoding_flag: bool = True) -> None:
    """The flags shared by `dqi train` and `dqi ablate`; their defaults are TrainConfig's (see `config_from_args`)."""
    defaults = TrainConfig()
    add = functools.partial(parser.add_argument, default=argparse.SUPPRESS)
    add("--labels", required=True, help="label Parquet file (`dqi label`)")
    add("--model", help=f"spanet, vit, hyperiqa, dbcnn or tres (default {defaults.model})")
    add("--preset", help="paper, official or small for spanet/vit (default paper); baselines have none")
    add("--epochs", type=int, help=f"default {defaults.epochs}")
    add("--batch-size", type=int, help=f"global batch (default {defaults.batch_size})")
    add("--lr", type=float, help=f"initial learning rate (default {defaults.lr})")
    add("--lr-min", type=float, help=f"final learning rate of the cosine (default {defaults.lr_min})")
    add("--loss", choices=["huber", "mse"], help=f"default {defaults.loss}")
    add("--huber-delta", type=float, help=f"Huber delta in DQI units (default {defaults.huber_delta})")
    add("--lds", action="store_true", help="label-distribution smoothing weights (released BDD100K config)")
    add("--seed", type=int, help=f"default {defaults.seed}")
    add("--grad-clip", type=float, help=f"max gradient norm, 0 = off (default {defaults.grad_clip})")
    add("--workers", type=int, help=f"DataLoader workers per process (default {defaults.workers})")
    add("--val-fraction", type=float, help=f"default {defaults.val_fraction}")
    add("--split-seed", type=int, help=f"default {defaults.split_seed}")
    add("--device", help="auto, cpu, cuda or cuda:N (default auto)")
    add("--amp", action="store_true", help="mixed precision (CUDA only)")
    add("--config", dest="config_file", metavar="FILE.yaml", help="train config YAML; flags given override it")
    add("--backbone-weights", metavar="FILE", help="local ImageNet weights for a baseline's backbone")
    add("--n-superpixels", type=int, metavar="K", help="SLIC segments; 0 = no superpixel branch")
    if position_encoding_flag:
        add("--no-position-encoding", dest="position_encoding", action="store_false",
            help="turn off the superpixel size/position encoding")
    add("--image-size", type=int, metavar="S", help="side of the resized square input")
    add("--no-standardize-target", dest="standardize_target", action="store_false",
        help="train on raw DQI values (target mean 0, std 1 in the model config) instead of standardised ones")


def config_from_args(args: argparse.Namespace, **fixed) -> TrainConfig:
    """TrainConfig from defaults, then `--config` YAML, then the flags given, then `fixed`."""
    values = {}
    if getattr(args, "config_file", None):
        values.update(read_config_file(args.config_file))
    names = {item.name for item in dataclasses.fields(TrainConfig)}
    values.update({key: value for key, value in vars(args).items() if key in names})
    values.update(fixed)
    return TrainConfig.from_dict(values)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_training_arguments(parser)
    parser.add_argument("--out", required=True, default=argparse.SUPPRESS, help="run folder, e.g. runs/NAME")
    parser.add_argument("--resume", action="store_true", default=argparse.SUPPRESS,
                        help="continue the run in --out from its last.pt")


def run(args: argparse.Namespace) -> int:
    train(config_from_args(args))
    return 0
