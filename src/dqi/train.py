"""`dqi train`: fit SPA-NET or an IQA baseline to the DQI labels of a dataset (paper section "SPA-NET").

The paper's recipe: Adam, 50 epochs, batch 16, the learning rate a cosine from 2e-5 down to 1e-6
over the run. Here the cosine is stepped once per optimizer step, from `lr` at the first step to
`lr_min` at the last; the authors' released code re-created its scheduler every epoch with
`eta_min` equal to the base rate, so its rate never moved.

A run folder holds `config.yaml`, `split.csv`, `metrics.csv` (one row per epoch), `last.pt` (weights,
optimizer, scheduler, RNG states, epoch, model and train config) and `best.pt` (highest validation
SRCC), and `summary.json` at the end. `--resume` continues from `last.pt`; the data order of each
epoch is drawn from `seed` and the epoch number alone, so a resumed run ends with the same weights
as one that was never stopped.

Under `torchrun` the same command trains with DistributedDataParallel (see `dqi.distributed` notes
in docs/training.md): `batch_size` is the global batch, split evenly over the ranks.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import yaml
from torch import nn

from dqi import data as dqi_data
from dqi.errors import ConfigError, DataError
from dqi.metrics import METRIC_NAMES, evaluate
from dqi.preprocess import check_keys

__all__ = ["TrainConfig", "Trainer", "train", "cosine_lr", "lds_weights", "target_scale", "add_arguments", "run"]

# Keys of a train config that may change between a run and its resume without changing its result.
_RESUMABLE_CHANGES = frozenset({"resume", "workers", "device", "out", "labels"})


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


def cosine_lr(step: int, total_steps: int, lr: float, lr_min: float) -> float:
    """Learning rate of optimizer step `step` (0-based) of `total_steps`: `lr` at the first, `lr_min` at the last."""
    progress = step / max(1, total_steps - 1)
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def _lr_factor(step: int, total_steps: int, lr: float, lr_min: float) -> float:
    return cosine_lr(step, total_steps, lr, lr_min) / lr


def lds_weights(targets: np.ndarray, kernel_size: int = 5, sigma: float = 2.0, bin_width: float = 1.0) -> np.ndarray:
    """Label-distribution smoothing weights (Yang et al., "Delving into Deep Imbalanced Regression", 2021).

    The targets are binned (`bin_width` DQI units), the square root of the bin counts is smoothed
    with a Gaussian window (`kernel_size` bins, `sigma`; peak 1), and each sample weighs the inverse
    of its bin's smoothed value, scaled so the weights average 1. These are the settings of the DIR
    code's "sqrt_inv + LDS gaussian 5/2" option that the authors' BDD100K config switches on.

    Returns:
        float32 (N,) weights, mean 1.
    """
    targets = np.asarray(targets, np.float64)
    bins = np.floor((targets - targets.min()) / bin_width).astype(np.int64)
    counts = np.bincount(bins).astype(np.float64)
    half = kernel_size // 2
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    window = np.exp(-offsets ** 2 / (2.0 * sigma ** 2))
    smoothed = np.convolve(np.sqrt(counts), window / window.max(), mode="same")
    weights = 1.0 / smoothed[bins]
    return (weights * (len(weights) / weights.sum())).astype(np.float32)


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r} asked for, but CUDA is not available")
        if name == "cuda":
            name = f"cuda:{local_rank}"
    elif name != "cpu":
        raise ConfigError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}")
    return torch.device(name)


@dataclass(frozen=True)
class _Distributed:
    """Where this process stands under torchrun (world size 1 without it)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_environment(cls) -> _Distributed:
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        return cls(int(os.environ.get("RANK", "0")), world_size, int(os.environ.get("LOCAL_RANK", "0")))

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()

    def sum(self, *values: float) -> list[float]:
        tensor = torch.tensor(values, dtype=torch.float64)
        if self.enabled:
            if torch.distributed.get_backend() == "nccl":
                tensor = tensor.cuda()
            torch.distributed.all_reduce(tensor)
        return tensor.cpu().tolist()

    def gather(self, value) -> list:
        if not self.enabled:
            return [value]
        gathered = [None] * self.world_size
        torch.distributed.all_gather_object(gathered, value)
        return gathered


def target_scale(targets: np.ndarray) -> dict[str, float]:
    """{"target_mean", "target_std"} of training targets (population std; 1 when they are all equal)."""
    targets = np.asarray(targets, np.float64)
    std = float(targets.std()) if len(targets) > 1 else 0.0
    return {"target_mean": float(targets.mean()), "target_std": std if std > 1e-6 else 1.0}


def _output_layer(model: nn.Module) -> nn.Linear | None:
    """The last registered `nn.Linear` with one output: the regression output of every model here."""
    found = None
    for module in model.modules():
        if isinstance(module, nn.Linear) and module.out_features == 1 and module.bias is not None:
            found = module
    return found


def _rng_state() -> dict:
    keys, pos, has_gauss, gauss = np.random.get_state()[1:]
    state = {"torch": torch.get_rng_state(),
             "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "gauss": float(gauss)},
             "python": [list(item) if isinstance(item, tuple) else item for item in random.getstate()]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state(("MT19937", numpy["keys"].numpy().astype(np.uint32), numpy["pos"], numpy["has_gauss"],
                         numpy["gauss"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class Trainer:
    """One training run; `run()` trains to the last epoch and returns the run folder.

    Build it, then `run()`. `model` is the bare (unwrapped) network, `config` the TrainConfig.
    """

    def __init__(self, config: TrainConfig) -> None:
        from dqi.models import create_model

        if not config.labels or not config.out:
            raise ConfigError("labels and out are required")
        self.config = config
        self.dist = _Distributed.from_environment()
        self.out = Path(config.out)
        self.device = resolve_device(config.device, self.dist.local_rank)
        if config.amp and self.device.type != "cuda":
            raise ConfigError("--amp needs a CUDA device")
        if config.batch_size % self.dist.world_size:
            raise ConfigError(f"batch_size {config.batch_size} is not a multiple of the {self.dist.world_size} ranks")
        self._init_distributed()
        self.labels = dqi_data.read_labels(config.labels)
        self.split = self._split()
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)
        train_targets = self.labels.set_index("frame_id").loc[self.split["train"], "dqi"].to_numpy(np.float64)
        overrides = config.model_overrides()
        if config.standardize_target:
            overrides = {**target_scale(train_targets), **overrides}  # explicit overrides win
        self.model = create_model(config.model, preset=config.preset, **overrides)
        self.target_mean = float(self.model.config.target_mean)
        self.target_std = float(self.model.config.target_std)
        output = _output_layer(self.model)
        if config.init_output_bias and output is not None:  # the output layer works in standardised units
            with torch.no_grad():
                output.bias.fill_((float(train_targets.mean()) - self.target_mean) / self.target_std)
        self.model.to(self.device)
        self.network = self.model
        if self.dist.enabled:
            device_ids = [self.device.index] if self.device.type == "cuda" else None
            self.network = nn.parallel.DistributedDataParallel(self.model, device_ids=device_ids)
        prep = self.model.config.preprocess
        self.train_set = dqi_data.DQIDataset(self.labels, prep, self.split["train"])
        self.val_set = dqi_data.DQIDataset(self.labels, prep, self.split["val"])
        self.weights = torch.from_numpy(lds_weights(self.train_set.targets, config.lds_kernel_size, config.lds_sigma)
                                        if config.lds else np.ones(len(self.train_set), np.float32))
        self.batch_per_rank = config.batch_size // self.dist.world_size
        self.train_sampler = torch.utils.data.DistributedSampler(
            self.train_set, num_replicas=self.dist.world_size, rank=self.dist.rank, shuffle=True, seed=config.seed)
        self.train_loader = self._loader(self.train_set, self.train_sampler)
        self.val_loader = self._loader(self.val_set, torch.utils.data.DistributedSampler(
            self.val_set, num_replicas=self.dist.world_size, rank=self.dist.rank, shuffle=False))
        self.steps_per_epoch = len(self.train_loader)
        self.total_steps = self.steps_per_epoch * config.epochs
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, functools.partial(
            _lr_factor, total_steps=self.total_steps, lr=config.lr, lr_min=config.lr_min))
        self.amp_dtype = None
        if config.amp:
            self.amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)
        self.start_epoch = 0
        self.best_srcc = -math.inf
        self.history: list[dict] = []

    # -- setup -----------------------------------------------------------------------------------
    def _init_distributed(self) -> None:
        if not self.dist.enabled or torch.distributed.is_initialized():
            return
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
            torch.distributed.init_process_group("nccl", device_id=self.device)
        else:
            # Two processes sharing the cores each get their share of intra-op threads.
            local_world = int(os.environ.get("LOCAL_WORLD_SIZE", self.dist.world_size))
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
            torch.distributed.init_process_group("gloo")

    def _split(self) -> dict[str, list[str]]:
        from dqi.datasets import split_frames

        path = self.out / "split.csv"
        if self.config.resume and path.is_file():
            return dqi_data.read_split(path)
        train_ids, val_ids = split_frames(self.labels["frame_id"].tolist(),
                                          train_fraction=1.0 - self.config.val_fraction, seed=self.config.split_seed)
        split = {"train": list(map(str, train_ids)), "val": list(map(str, val_ids))}
        if len(split["train"]) < 1 or len(split["val"]) < 2:
            raise DataError(f"split of {len(self.labels)} frames gives {len(split['train'])} train and "
                            f"{len(split['val'])} validation frames; need >= 1 and >= 2", self.config.labels)
        return split

    def _loader(self, dataset, sampler) -> torch.utils.data.DataLoader:
        workers = self.config.workers
        return torch.utils.data.DataLoader(
            dataset, batch_size=self.batch_per_rank, sampler=sampler, num_workers=workers,
            pin_memory=self.device.type == "cuda", persistent_workers=workers > 0,
            # An explicit generator keeps the loaders from drawing on the global RNG (dropout's),
            # which would make a resumed run differ from an uninterrupted one.
            generator=torch.Generator().manual_seed(self.config.seed))

    # -- run folder --------------------------------------------------------------------------------
    def _prepare_folder(self) -> None:
        last = self.out / "last.pt"
        if last.is_file() and not self.config.resume:
            raise ConfigError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        if self.config.resume and last.is_file():
            self._load(last)
        if not self.dist.main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        dqi_data.write_split(self.out / "split.csv", self.split["train"], self.split["val"])
        config = {"model_name": self.config.model, "model": self.model.config.to_dict(), "train": self.config.to_dict()}
        (self.out / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")

    def _load(self, path: Path) -> None:
        from dqi.models.checkpoint import load_checkpoint

        checkpoint = load_checkpoint(path)  # weights_only=True; DataError naming the file when corrupt
        missing = [key for key in ("train_config", "optimizer", "scheduler", "scaler", "rng", "epoch", "best_srcc",
                                   "history") if key not in checkpoint]
        if missing:
            raise DataError(f"not a `dqi train` checkpoint, cannot resume: missing {', '.join(missing)}", path)
        saved = checkpoint["train_config"]
        changed = sorted(key for key, value in self.config.to_dict().items()
                         if key not in _RESUMABLE_CHANGES and saved.get(key) != value)
        if changed:
            raise ConfigError(f"cannot resume {self.out}: settings differ from the run's: "
                              + ", ".join(f"{key} {saved.get(key)!r} -> {getattr(self.config, key)!r}"
                                          for key in changed))
        if checkpoint["config"] != self.model.config.to_dict():
            raise DataError("the model these settings build differs from the checkpoint's (was dqi.models changed?)",
                            path)
        self.model.load_state_dict(checkpoint["state_dict"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.scheduler.load_state_dict(checkpoint["scheduler"])
        self.scaler.load_state_dict(checkpoint["scaler"])
        _set_rng_state(checkpoint["rng"])
        self.start_epoch = int(checkpoint["epoch"])
        self.best_srcc = float(checkpoint["best_srcc"])
        self.history = [dict(row) for row in checkpoint["history"]]

    def _save(self, name: str, epoch: int, val_metrics: dict) -> None:
        from dqi.models.checkpoint import save_checkpoint

        save_checkpoint(self.out / name, self.model, epoch=epoch, optimizer=self.optimizer.state_dict(),
                        scheduler=self.scheduler.state_dict(), scaler=self.scaler.state_dict(), rng=_rng_state(),
                        train_config=self.config.to_dict(), best_srcc=self.best_srcc, val_metrics=val_metrics,
                        history=self.history)

    # -- loops -------------------------------------------------------------------------------------
    def _to_device(self, batch: dict) -> dict:
        return {key: value.to(self.device, non_blocking=True) for key, value in batch.items()}

    def _loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-sample loss on standardised values; Huber's delta (DQI units) is standardised with them.

        Equal to the loss in DQI units divided by target_std ** 2 (`_train_epoch` reports it times that).
        """
        pred = (pred - self.target_mean) / self.target_std
        target = (target - self.target_mean) / self.target_std
        if self.config.loss == "huber":
            return nn.functional.huber_loss(pred, target, delta=self.config.huber_delta / self.target_std,
                                            reduction="none")
        return nn.functional.mse_loss(pred, target, reduction="none")

    def _train_epoch(self, epoch: int, bar) -> float:
        self.network.train()
        self.train_sampler.set_epoch(epoch)
        loss_sum = count = 0.0
        for batch in self.train_loader:
            batch = self._to_device(batch)
            weights = self.weights[batch["index"].cpu()].to(self.device)
            with torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                                enabled=self.amp_dtype is not None):
                pred = self.network(batch).float()
            per_sample = self._loss(pred, batch["target"])
            loss = (per_sample * weights).mean()
            if not torch.isfinite(loss):
                raise DataError(f"loss became {loss.item()} at epoch {epoch + 1}; lower --lr or check the labels",
                                self.config.labels)
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()
            if self.config.grad_clip > 0:
                self.scaler.unscale_(self.optimizer)
                nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.scheduler.step()
            loss_sum += float(loss.detach()) * len(pred)
            count += len(pred)
            if bar is not None:
                bar.set_postfix(epoch=f"{epoch + 1}/{self.config.epochs}",
                                loss=f"{loss.item() * self.target_std ** 2:.3g}",
                                lr=f"{self.optimizer.param_groups[0]['lr']:.2e}")
                bar.update(1)
        loss_sum, count = self.dist.sum(loss_sum, count)
        return loss_sum / max(count, 1.0) * self.target_std ** 2  # in DQI units, as without standardisation

    @torch.no_grad()
    def predict(self, loader) -> tuple[np.ndarray, np.ndarray]:
        """Predictions of every item of `loader`'s dataset, gathered over the ranks: (pred, target), (N,) each."""
        self.model.eval()
        indices, preds = [], []
        for batch in loader:
            batch = self._to_device(batch)
            with torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                                enabled=self.amp_dtype is not None):
                preds.append(self.model(batch).float().cpu())
            indices.append(batch["index"].cpu())
        local = (torch.cat(indices).numpy(), torch.cat(preds).numpy())
        merged = np.full(len(loader.dataset), np.nan)
        # The distributed sampler pads the last shard with repeats; writing by index drops them.
        for index, pred in self.dist.gather(local):
            merged[index] = pred
        return merged, loader.dataset.targets.astype(np.float64)

    def run(self, stop_after_epochs: int | None = None) -> Path:
        """Train from the first unfinished epoch to the last; returns the run folder.

        Args:
            stop_after_epochs: return after this many epochs of this session (a job under a time
                limit, or a test of `resume`); `resume` continues where it stopped.
        """
        from tqdm import tqdm

        self._prepare_folder()
        self.dist.barrier()
        config = self.config
        if self.start_epoch >= config.epochs:
            if self.dist.main:
                print(f"{self.out}: all {config.epochs} epochs done already")
            return self.out
        bar = None
        if self.dist.main:
            bar = tqdm(total=self.total_steps, initial=self.start_epoch * self.steps_per_epoch, unit="step",
                       desc=f"train {config.model}", dynamic_ncols=True)
        run_start = time.perf_counter()
        try:
            end_epoch = config.epochs if stop_after_epochs is None else min(config.epochs,
                                                                             self.start_epoch + stop_after_epochs)
            for epoch in range(self.start_epoch, end_epoch):
                start = time.perf_counter()
                lr = self.optimizer.param_groups[0]["lr"]
                train_loss = self._train_epoch(epoch, bar)
                pred, target = self.predict(self.val_loader)
                if self.dist.main:
                    val = evaluate(pred, target)
                    best = val["srcc"] > self.best_srcc
                    self.best_srcc = max(self.best_srcc, val["srcc"])
                    self.history.append({"epoch": epoch + 1, "lr": lr, "train_loss": train_loss,
                                         **{f"val_{name}": val[name] for name in METRIC_NAMES},
                                         "seconds": time.perf_counter() - start})
                    # last.pt goes last: a kill before it re-runs this epoch, which gives the same files.
                    pd.DataFrame(self.history).to_csv(self.out / "metrics.csv", index=False)
                    if best:
                        self._save("best.pt", epoch + 1, val)
                    self._save("last.pt", epoch + 1, val)
                    bar.write(f"epoch {epoch + 1}/{config.epochs}: loss {train_loss:.4g}  val srcc {val['srcc']:.3f}"
                              f"  plcc {val['plcc']:.3f}  r2 {val['r2']:.3f}" + ("  (best)" if best else ""))
                self.dist.barrier()
        finally:
            if bar is not None:
                bar.close()
        self._check_replicas()
        if self.dist.main and end_epoch == config.epochs:
            self._write_summary(time.perf_counter() - run_start)
        return self.out

    def _check_replicas(self) -> None:
        """Under DDP every rank must end with the same weights; a mismatch is a bug, never a result to keep."""
        if not self.dist.enabled:
            return
        digest = hashlib.sha256()
        for tensor in self.model.state_dict().values():
            digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        digests = self.dist.gather(digest.hexdigest())
        if len(set(digests)) != 1:
            raise RuntimeError(f"DDP ranks hold different weights after training: {digests}")

    def _write_summary(self, seconds: float) -> None:
        history = pd.DataFrame(self.history)
        best = history.loc[history["val_srcc"].idxmax()]
        summary = {"model": self.config.model, "preset": getattr(self.model.config, "preset", None),
                   "parameters": sum(p.numel() for p in self.model.parameters()),
                   "epochs": self.config.epochs, "best_epoch": int(best["epoch"]),
                   "best_val": {name: float(best[f"val_{name}"]) for name in METRIC_NAMES},
                   "n_train": len(self.train_set), "n_val": len(self.val_set), "labels": str(self.config.labels),
                   "device": str(self.device), "world_size": self.dist.world_size, "seconds_this_session": seconds}
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
        print(f"best epoch {summary['best_epoch']}: " + "  ".join(
            f"{name} {value:.3f}" for name, value in summary["best_val"].items()) + f"\nrun folder: {self.out}")


def train(config: TrainConfig) -> Path:
    """Train one run (see `TrainConfig`); returns the run folder. Works alone and under torchrun."""
    trainer = Trainer(config)
    try:
        return trainer.run()
    finally:
        if trainer.dist.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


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
        values.update(_read_yaml(args.config_file))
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
