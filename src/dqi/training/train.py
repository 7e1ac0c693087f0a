"""`dqi train`: fit SPA-NET or an IQA baseline to the DQI labels of a dataset (paper section "SPA-NET").

The paper's recipe: Adam, 50 epochs, batch 16, the learning rate a cosine from 2e-5 down to 1e-6
over the run. Here the cosine is stepped once per optimizer step, from `lr` at the first step to
`lr_min` at the last; the authors' released code re-created its scheduler every epoch with
`eta_min` equal to the base rate, so its rate never moved.

A run folder holds `config.yaml`, `split.csv`, `metrics.csv` (one row per epoch), `last.pt` (weights,
optimizer, scheduler, RNG states, epoch, model and train config) and `best.pt` (highest validation
SRCC), and `summary.json` at the end. A rerun continues from `last.pt` (`--restart` starts over); the data order of each
epoch is drawn from `seed` and the epoch number alone, so a resumed run ends with the same weights
as one that was never stopped.

Under `torchrun` the same command trains with DistributedDataParallel (`dqi.training.distributed`; notes in
docs/training.md): `batch_size` is the global batch, split evenly over the ranks.

The module holds the config and the command line; the loop is `dqi.training.trainer.Trainer`, re-exported
here with the recipe's functions (`cosine_lr`, `lds_weights`, `target_scale`) and `resolve_device`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from dqi._util.arguments import (
    GivenAction,
    add_labels,
    add_restart,
    deprecated,
    given,
    non_negative_int,
    positive_int,
)
from dqi.errors import ConfigError
from dqi.inference.preprocess import check_keys
from dqi.training.distributed import resolve_device
from dqi.training.trainer import Trainer, cosine_lr, lds_weights, target_scale

__all__ = ["TrainConfig", "Trainer", "train", "cosine_lr", "lds_weights", "target_scale", "resolve_device",
           "add_training_arguments", "config_from_args", "clear_run", "add_arguments", "run"]


@dataclass
class TrainConfig:
    """Everything `dqi train` needs; loaded from YAML with unknown keys rejected.

    Attributes:
        labels: label Parquet file (`dqi label`).
        out: run folder.
        model, preset: passed to `dqi.models.create_model` (preset None: SPA-NET's "paper"; baselines have none).
        epochs, batch_size: epochs and the global batch (split over the ranks under torchrun).
        lr, lr_min: cosine learning rate from `lr` (first step) to `lr_min` (last step).
        loss, huber_delta: "huber" (delta in DQI units) or "mse".
        lds, lds_kernel_size, lds_sigma: label-distribution smoothing weights of the loss (Yang et al. 2021).
        seed: model initialisation, dropout and per-epoch data order.
        grad_clip: max gradient norm; 0 turns clipping off.
        workers: DataLoader worker processes per rank (superpixels are computed there).
        val_fraction, split_seed: the train/val split (`dqi.datasets.split_frames`).
        device: "auto", "cpu", "cuda" or "cuda:N".
        amp: mixed precision (CUDA only).
        resume: continue from RUN/last.pt.
        backbone_weights: local ImageNet weights for the baselines' backbones.
        n_superpixels, position_encoding, image_size: common model overrides (None = the preset's).
        overrides: any other model config fields, e.g. {"dim": 64, "depth": 1}.
        init_output_bias: start the output layer's bias at the mean training DQI.
        standardize_target: store the mean and standard deviation of the training targets in the model
            config (`target_mean`, `target_std`: the network's output is de-standardised with them, so
            predictions are DQI units) and compute the loss on standardised values, the Huber delta
            becoming `huber_delta / target_std`. Off: mean 0, std 1, the loss in DQI units.
    """

    labels: str = ""
    out: str = ""
    model: str = "spanet"
    preset: str | None = None
    epochs: int = 50
    batch_size: int = 16
    lr: float = 2e-5
    lr_min: float = 1e-6
    loss: str = "huber"
    huber_delta: float = 20.0
    lds: bool = False
    lds_kernel_size: int = 5
    lds_sigma: float = 2.0
    seed: int = 0
    grad_clip: float = 1.0
    workers: int = 2
    val_fraction: float = 0.4
    split_seed: int = 0
    device: str = "auto"
    amp: bool = False
    resume: bool = False
    backbone_weights: str | None = None
    n_superpixels: int | None = None
    position_encoding: bool | None = None
    image_size: int | None = None
    overrides: dict = field(default_factory=dict)
    init_output_bias: bool = True
    standardize_target: bool = True

    def __post_init__(self) -> None:
        if self.loss not in ("huber", "mse"):
            raise ConfigError(f"loss must be 'huber' or 'mse', got {self.loss!r}")
        checks = [(self.epochs >= 1, "epochs must be >= 1"), (self.batch_size >= 1, "batch_size must be >= 1"),
                  (self.lr > 0 and 0 <= self.lr_min <= self.lr, "need 0 <= lr_min <= lr and lr > 0"),
                  (0 < self.val_fraction < 1, "val_fraction must be in (0, 1)"),
                  (self.huber_delta > 0, "huber_delta must be > 0"), (self.grad_clip >= 0, "grad_clip must be >= 0"),
                  (self.workers >= 0, "workers must be >= 0"),
                  (self.lds_kernel_size >= 1 and self.lds_kernel_size % 2 == 1, "lds_kernel_size must be odd"),
                  (self.lds_sigma > 0, "lds_sigma must be > 0")]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"{message} (train config: {self._short()})")
        if not isinstance(self.overrides, dict):
            raise ConfigError(f"overrides must be a mapping, got {type(self.overrides).__name__}")

    def _short(self) -> str:
        return ", ".join(f"{key}={value}" for key, value in dataclasses.asdict(self).items()
                         if key in ("epochs", "batch_size", "lr", "lr_min", "val_fraction"))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        check_keys(cls, values, "train config")
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> TrainConfig:
        return cls.from_dict(_read_yaml(path))

    def model_overrides(self) -> dict:
        """Keyword arguments for `create_model` besides name and preset."""
        overrides = dict(self.overrides)
        for key in ("n_superpixels", "image_size", "position_encoding", "backbone_weights"):
            if getattr(self, key) is not None:
                overrides[key] = getattr(self, key)
        return overrides


def _read_yaml(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {error}") from error
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a mapping of train config keys")
    return values


def train(config: TrainConfig) -> Path:
    """Train one run (see `TrainConfig`); returns the run folder. Works alone and under torchrun."""
    trainer = Trainer(config)
    try:
        return trainer.run()
    finally:
        trainer.dist.close()


# -- command line -------------------------------------------------------------------------------------
def add_training_arguments(parser: argparse.ArgumentParser, *, position_encoding_flag: bool = True) -> None:
    """The flags shared by `dqi train` and `dqi ablate`; their defaults are TrainConfig's (see `config_from_args`)."""
    defaults = TrainConfig()

    def add(flag: str, *, dest: str | None = None, switch: bool | None = None, **kwargs) -> None:
        # GivenAction: `config_from_args` lays only the flags given over a --config YAML
        dest = dest or flag.lstrip("-").replace("-", "_")
        if switch is not None:
            kwargs.update(nargs=0, const=switch)
        parser.add_argument(flag, dest=dest, action=GivenAction, default=getattr(defaults, dest, None), **kwargs)

    add_labels(parser)
    add("--model", metavar="NAME", help="architecture: spanet, vit, hyperiqa, dbcnn or tres")
    add("--preset", metavar="NAME", help="paper, official or small for spanet/vit (none: paper); baselines have none")
    add("--epochs", type=positive_int, metavar="N", help="epochs")
    add("--batch-size", type=positive_int, metavar="N", help="global batch (split over the ranks under torchrun)")
    add("--lr", type=float, metavar="X", help="initial learning rate")
    add("--lr-min", type=float, metavar="X", help="final learning rate of the cosine")
    add("--loss", choices=["huber", "mse"], help="loss of the regression")
    add("--huber-delta", type=float, metavar="X", help="Huber delta in DQI units")
    add("--lds", switch=True, help="label-distribution smoothing weights (released BDD100K config)")
    add("--seed", type=int, metavar="N", help="model initialisation, dropout and per-epoch data order")
    add("--grad-clip", type=float, metavar="X", help="max gradient norm, 0 = off")
    # TrainConfig keeps the field name `workers` (config YAMLs and checkpoints use it); the flag is the grammar's
    add("--loader-workers", dest="workers", type=non_negative_int, metavar="N",
        help="DataLoader worker processes per rank (superpixels are computed there)")
    add("--val-fraction", type=float, metavar="X", help="share of the frames held out for validation")
    add("--split-seed", type=int, metavar="N", help="seed of the train/val split")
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
        values.update(_read_yaml(args.config_file))
    names = {item.name for item in dataclasses.fields(TrainConfig)}
    flags = given(args) | {"labels", "out"}
    values.update({key: value for key, value in vars(args).items() if key in names and key in flags})
    values.update(fixed)
    return TrainConfig.from_dict(values)


# what a run folder holds (docs/training.md): removed by --restart before a run starts over
RUN_FILES = ("last.pt", "best.pt", "summary.json", "metrics.csv", "split.csv", "config.yaml", "eval.json")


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
    if args.restart:
        clear_run(args.out)
    train(config_from_args(args, resume=True))
    return 0
