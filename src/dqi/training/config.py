"""`TrainConfig`: everything `dqi train` needs, and its loading from YAML with keys and value types checked.

A value of the wrong type gets one `ConfigError` naming the key, the file and the type wanted; the
string "false" is not a boolean, "0" not an integer, "fast" not a number (an integer is a number).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from dqi._util.arguments import non_negative_int, option, positive_int
from dqi._util.config import check_field_types, check_keys, config_from_dict, config_to_dict, load_yaml
from dqi.errors import ConfigError, yaml_problem
from dqi.registry import get_predictor, trainable_predictors
from dqi.training.recipe import BEST_BY, OPTIMIZERS, RECIPES, get_recipe

__all__ = ["TrainConfig", "RECIPE_FIELDS", "check_field_types", "read_config_file", "BEFORE_THE_FIELD",
           "RESUMABLE_CHANGES"]

# Keys of a train config that may change between a run and its resume without changing its result.
RESUMABLE_CHANGES = frozenset({"resume", "workers", "device", "out", "labels"})
# What a run saved before a train config field existed did: its value when comparing a resume.
BEFORE_THE_FIELD = {"test_fraction": 0.0, "target": "dqi", "detections": None, "dataset": None, "recipe": "paper",
                    "optimizer": "adam", "weight_decay": 0.0, "warmup_epochs": 0.0, "flip": False,
                    "best_by": "val_srcc", "base": "spanet", "saliency": "residual", "inputs": "image"}

# The fields a recipe sets when they are left None (`dqi.training.recipe.Recipe`).
RECIPE_FIELDS = ("epochs", "batch_size", "lr", "lr_min", "grad_clip", "optimizer", "weight_decay", "warmup_epochs",
                 "flip", "best_by")


@dataclass
class TrainConfig:
    """Everything `dqi train` needs; loaded from YAML with unknown keys and ill-typed values rejected.

    Attributes:
        labels: label Parquet file (`dqi label`).
        out: run folder.
        model, preset: passed to `dqi.models.create_model` (preset None: SPA-NET's "paper"; baselines have none).
        recipe: "paper", "authors" or "fast" (`dqi.training.recipe.RECIPES`): the defaults of the fields
            below that are left None (epochs, batch_size, lr, lr_min, grad_clip, optimizer, weight_decay,
            warmup_epochs, flip, best_by; dropout of SPA-NET). After construction they hold the values used.
        epochs, batch_size: epochs and the global batch (split over the ranks under torchrun).
        lr, lr_min: cosine learning rate from `lr` (first step after the warm-up) to `lr_min` (last step).
        optimizer, weight_decay: "adam" or "adamw" and its weight decay (`dqi.training.recipe.Recipe`).
        warmup_epochs: linear warm-up of the learning rate, in epochs (rounded to optimizer steps).
        flip: mirror each training frame left-right with probability 1/2 (before its superpixels).
        best_by: "val_srcc" or "val_loss" (the validation mean absolute error): what picks best.pt.
        loss, huber_delta: "huber" (delta in DQI units) or "mse".
        lds, lds_kernel_size, lds_sigma: label-distribution smoothing weights of the loss (Yang et al. 2021,
            `dqi.training.recipe.lds_weights`).
        seed: model initialisation, dropout and per-epoch data order.
        grad_clip: max gradient norm; 0 turns clipping off.
        workers: DataLoader worker processes per rank (superpixels are computed there).
        val_fraction, test_fraction, split_seed: the train/val/test split by frame (`dqi.datasets.split_frames`;
            train is the rest, 0.6 by default). The best epoch is chosen on val; `dqi eval` reports on test.
            `test_fraction: 0` is the paper's two-way split.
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
        target: the label column to learn (`dqi`; or any numeric column: `object_term`, `f1`, `recall`,
            `precision`, `ap50`, ...); it travels in the checkpoint, the ONNX metadata and predict's CSV.
        detections, dataset: the detector's output on the labelled frames (a `dqi detect` file) and the
            dataset spec it is keyed by: the closed-form models `online-dqi`, `confidence` and
            `detection-summary` need them (`dqi.training.closed_form`), and the hybrid with
            `inputs: image+detections`.
        base, saliency, inputs: the hybrid model (`dqi.models.hybrid`): its network ("spanet" or "vit"), how it
            uses the exact saliency term ("residual": the network learns the rest of the saliency line;
            "input": S goes into the fusion head) and its inputs ("image", or "image+detections": the
            detection summary of `detections` into the fusion head too).
    """

    # `option(default, help, ...)`: the field's `dqi train` / `dqi ablate` flag (`add_config_arguments`); a field
    # without a help line has none. `model`'s help is `dqi.training.train.MODEL_HELP`.
    labels: str = ""
    out: str = ""
    model: str = option("spanet", metavar="NAME", choices=trainable_predictors())
    preset: str | None = option(None, f"{', '.join(get_predictor('spanet').presets)} for spanet, vit and the hybrid "
                                      "(none: paper); the IQA baselines and closed forms have none", metavar="NAME")
    recipe: str = option("paper", "training recipe, the defaults of the flags whose help says 'the recipe's' "
                                  "(docs/spanet.md): paper, authors (release) or fast", choices=RECIPES)
    epochs: int | None = option(None, "epochs (none: the recipe's)", type=positive_int)
    batch_size: int | None = option(None, "global batch, split over the ranks under torchrun (none: the recipe's)",
                                    type=positive_int)
    lr: float | None = option(None, "peak learning rate (none: the recipe's)")
    lr_min: float | None = option(None, "final learning rate of the cosine (none: the recipe's)")
    loss: str = option("huber", "loss of the regression", choices=("huber", "mse"))
    huber_delta: float = option(20.0, "Huber delta in DQI units")
    lds: bool = option(False, "label-distribution smoothing weights (released BDD100K config)")
    lds_kernel_size: int = 5
    lds_sigma: float = 2.0
    seed: int = option(0, "model initialisation, dropout and per-epoch data order")
    grad_clip: float | None = option(None, "max gradient norm, 0 = off (none: the recipe's)")
    optimizer: str | None = option(None, "adam or adamw (none: the recipe's)", choices=OPTIMIZERS)
    weight_decay: float | None = option(None, "the optimizer's weight decay (none: the recipe's)")
    warmup_epochs: float | None = option(None, "linear learning-rate warm-up (none: the recipe's)")
    flip: bool | None = option(None, "mirror training frames left-right at random (none: the recipe's)",
                               no_help="no flipping, whatever the recipe")
    best_by: str | None = option(None, "what picks best.pt: highest val SRCC or lowest val loss (MAE) (none: the "
                                       "recipe's)", choices=BEST_BY)
    # the field keeps the name `workers` (config YAMLs and checkpoints use it); the flag is the grammar's
    workers: int = option(2, "DataLoader worker processes per rank (superpixels are computed there)",
                          flag="--loader-workers", type=non_negative_int)
    val_fraction: float = option(0.2, "share of the frames held out for validation (best epoch)")
    test_fraction: float = option(0.2, "share of the frames held out for testing (`dqi eval`)")
    split_seed: int = option(0, "seed of the train/val/test split")
    device: str = option("auto", "auto (CUDA when there is a GPU, else cpu), cpu, cuda or cuda:N", metavar="DEVICE")
    amp: bool = option(False, "mixed precision (CUDA only)")
    resume: bool = False
    backbone_weights: str | None = option(None, "local ImageNet weights for a baseline's backbone", metavar="FILE")
    n_superpixels: int | None = option(None, "SLIC segments; 0 = no superpixel branch (none: the preset's)",
                                       type=non_negative_int)
    position_encoding: bool | None = option(None, "turn off the superpixel size/position encoding",
                                            flag="--no-position-encoding")
    image_size: int | None = option(None, "side of the resized square input (none: the preset's)", type=positive_int)
    overrides: dict = field(default_factory=dict)
    init_output_bias: bool = True
    standardize_target: bool = option(True, "train on raw DQI values (target mean 0, std 1 in the model config) "
                                            "instead of standardised ones")
    target: str = option("dqi", "label column to learn: dqi, or object_term, f1, recall, precision, ap50, ...",
                         metavar="COLUMN")
    detections: str | None = option(None, "the detector's output on the labelled frames (`dqi detect`): needed by "
                                          "online-dqi, confidence, detection-summary and --inputs image+detections",
                                    metavar="PATH")
    dataset: str | None = option(None, "the dataset the --detections file is keyed by (a COCO results file)",
                                 metavar="SPEC")
    base: str = option("spanet", "hybrid: the network beside the saliency line", metavar="NAME",
                       choices=("spanet", "vit"))
    saliency: str = option("residual", "hybrid: the network learns the residual of the saliency line, or takes S in "
                                       "its fusion head", metavar="WAY", choices=("residual", "input"))
    inputs: str = option("image", "hybrid: image+detections feeds the detection summary of --detections to the "
                                  "fusion head", metavar="NAME", choices=("image", "image+detections"))

    def __post_init__(self) -> None:
        # Python callers and flags reach here without a file; YAML values were checked with theirs already.
        for key, value in check_field_types(type(self), dataclasses.asdict(self), "train config").items():
            setattr(self, key, value)
        recipe = get_recipe(self.recipe)
        for key in RECIPE_FIELDS:  # the recipe's defaults; values given win
            if getattr(self, key) is None:
                setattr(self, key, getattr(recipe, key))
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"optimizer must be one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}")
        if self.best_by not in BEST_BY:
            raise ConfigError(f"best_by must be one of {', '.join(BEST_BY)}, got {self.best_by!r}")
        if self.loss not in ("huber", "mse"):
            raise ConfigError(f"loss must be 'huber' or 'mse', got {self.loss!r}")
        if not get_predictor(self.model).trainable:  # an unknown name raises, with the close matches
            raise ConfigError(f"{self.model!r} is the frames' own label, no model to train; `dqi train` fits "
                              f"{', '.join(trainable_predictors())}")
        # no network: overrides of one would be dropped without a word. The shared network options (image_size,
        # n_superpixels, ...) are left alone: the demo and `dqi assess` pass them to every predictor.
        if get_predictor(self.model).family == "closed-form" and self.overrides:
            raise ConfigError(f"{self.model} is a closed form with no network: overrides "
                              f"{', '.join(f'{key}={value!r}' for key, value in self.overrides.items())} would set "
                              "nothing (overrides are a network's)")
        if self.inputs != "image" and self.model != "hybrid":
            raise ConfigError(f"inputs {self.inputs!r} are for the hybrid model (--model hybrid), not {self.model!r}")
        checks = [(self.base in ("spanet", "vit"), f"base must be spanet or vit, got {self.base!r}"),
                  (self.saliency in ("residual", "input"),
                   f"saliency must be residual or input, got {self.saliency!r}"),
                  (self.inputs in ("image", "image+detections"),
                   f"inputs must be image or image+detections, got {self.inputs!r}"),
                  (self.epochs >= 1, "epochs must be >= 1"), (self.batch_size >= 1, "batch_size must be >= 1"),
                  (self.lr > 0 and 0 <= self.lr_min <= self.lr, "need 0 <= lr_min <= lr and lr > 0"),
                  (0 < self.val_fraction < 1, "val_fraction must be in (0, 1)"),
                  (0 <= self.test_fraction < 1, "test_fraction must be in [0, 1)"),
                  (self.val_fraction + self.test_fraction < 1, "val_fraction + test_fraction must be < 1"),
                  (self.huber_delta > 0, "huber_delta must be > 0"), (self.grad_clip >= 0, "grad_clip must be >= 0"),
                  (self.workers >= 0, "workers must be >= 0"), (self.weight_decay >= 0, "weight_decay must be >= 0"),
                  (self.warmup_epochs >= 0, "warmup_epochs must be >= 0"),
                  (self.lds_kernel_size >= 1 and self.lds_kernel_size % 2 == 1, "lds_kernel_size must be odd"),
                  (self.lds_sigma > 0, "lds_sigma must be > 0")]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"{message} (train config: {self._short()})")

    def _short(self) -> str:
        return ", ".join(f"{key}={value}" for key, value in dataclasses.asdict(self).items()
                         if key in ("epochs", "batch_size", "lr", "lr_min", "val_fraction", "test_fraction"))

    def to_dict(self) -> dict:
        return config_to_dict(self)

    def changes_from(self, saved: dict) -> dict[str, tuple]:
        """The settings whose change would change a finished or resumed run's result: key -> (saved, now).

        `saved`: another run's `to_dict()` (a checkpoint's `train_config`, `config.yaml`'s `train`). A field
        it lacks (written before the field existed) counts as `BEFORE_THE_FIELD`'s value, which is what that
        run did; the fields of `RESUMABLE_CHANGES` (where the labels and outputs are, the device, the loader
        workers) may differ.
        """
        saved = {**BEFORE_THE_FIELD, **saved}
        return {key: (saved.get(key), value) for key, value in self.to_dict().items()
                if key not in RESUMABLE_CHANGES and saved.get(key) != value}

    def split(self, frame_ids):
        """The train / validation / test frame ids of these settings' split (`dqi.datasets.split_frames`): the
        trainer, the closed-form fit and the demo's model gate all divide the labels by it."""
        from dqi.datasets import split_frames

        return split_frames(frame_ids, val_fraction=self.val_fraction, test_fraction=self.test_fraction,
                            seed=self.split_seed)

    @classmethod
    def from_dict(cls, values: dict, source: str = "train config") -> TrainConfig:
        """From a mapping of field values, their types checked; `source` (a file name) is named in errors."""
        return config_from_dict(cls, values, where=source, check_types=True)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> TrainConfig:
        return cls.from_dict(read_config_file(path), str(path))

    def model_overrides(self) -> dict:
        """Keyword arguments for `create_model` besides name and preset."""
        overrides = dict(self.overrides)
        if self.model in ("spanet", "vit"):  # the recipe's SPA-NET defaults (dropout); explicit overrides win
            overrides = {**get_recipe(self.recipe).model, **overrides}
        for key in ("n_superpixels", "image_size", "position_encoding", "backbone_weights"):
            if getattr(self, key) is not None:
                overrides[key] = getattr(self, key)
        return overrides


def read_config_file(path: str | os.PathLike) -> dict:
    """The mapping of a train config YAML file, its keys and value types checked (errors name the file)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        values = load_yaml(path.read_text(encoding="utf-8"))  # safe, and a key given twice is refused
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {yaml_problem(error)}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a mapping of train config keys")
    check_keys(TrainConfig, values, str(path))
    return check_field_types(TrainConfig, values, str(path))
