"""The training loop of `dqi train`: `Trainer`, whose session owns the process group and the global RNGs.

`dqi.training.config` holds `TrainConfig`, `dqi.training.recipe` the learning rate, LDS weights and
target scale, `dqi.training.distributed` the torchrun/DDP plumbing; `dqi.training.train` is the command
and re-exports them. What a run folder holds and why a resumed run ends with the weights of an
uninterrupted one: see `dqi.training.train` and docs/training.md.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import random
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import yaml
from torch import nn

from dqi._util.files import write_atomic, write_csv
from dqi.errors import ConfigError, DataError
from dqi.metrics import METRIC_NAMES, evaluate
from dqi.quality.labels import check_varies, read_labels, target_values
from dqi.training import data as dqi_data
from dqi.training.config import TrainConfig
from dqi.training.distributed import Distributed, resolve_device
from dqi.training.recipe import lds_weights, lr_factor, target_scale

__all__ = ["Trainer"]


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


@contextlib.contextmanager
def _seeded_rngs(seed: int, device: torch.device):
    """The global RNGs (torch's CPU and `device` generators, numpy, random) seeded for a training session,
    and the caller's states given back after it.

    Model initialisation and dropout draw on torch's global generators (the data order and the loaders
    have their own), so a session's draws depend on `seed` alone, and the caller's draws after it are
    what they would have been without it.
    """
    numpy_state, python_state = np.random.get_state(), random.getstate()
    with torch.random.fork_rng(devices=[device.index] if device.type == "cuda" else []):
        torch.default_generator.manual_seed(seed)
        if device.type == "cuda":
            torch.cuda.default_generators[device.index].manual_seed(seed)
        np.random.seed(seed)
        random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(numpy_state)
            random.setstate(python_state)


class Trainer:
    """One training run. A session (`with Trainer(config) as trainer:`) holds the process group and the RNGs.

    Building a Trainer only checks the config and resolves the device: no process group, no RNG, no file.
    Entering it joins the process group under torchrun (and leaves it on exit, if this Trainer started
    it; a group the caller started stays), seeds the global RNGs (the caller's states come back on
    exit), reads the labels, splits them, builds the model, loaders and optimizer, and on `resume`
    loads `last.pt`. An error anywhere in the session, setup included, closes it the same way.
    `run()` trains to the last epoch and returns the run folder; called outside a session, it opens
    one for itself, so `Trainer(config).run()` is a whole run.

    In a session: `model` is the bare network (its BatchNorm layers SyncBatchNorm under NCCL),
    `network` what is trained (DistributedDataParallel around `model` under torchrun), `split` the
    frame ids of "train", "val" and "test" (the trainer never reads the test frames).
    """

    def __init__(self, config: TrainConfig) -> None:
        if not config.labels or not config.out:
            raise ConfigError("labels and out are required")
        self.config = config
        self.dist = Distributed.from_environment()
        self.out = Path(config.out)
        self.device = resolve_device(config.device, self.dist.local_rank)
        if config.amp and self.device.type != "cuda":
            raise ConfigError("--amp needs a CUDA device")
        if config.batch_size % self.dist.world_size:
            raise ConfigError(f"batch_size {config.batch_size} is not a multiple of the {self.dist.world_size} ranks")
        self._session: contextlib.ExitStack | None = None
        self._folder_written = False

    # -- the session -------------------------------------------------------------------------------
    def __enter__(self) -> Trainer:
        if self._session is not None:
            raise RuntimeError("this Trainer's session is open already")
        with contextlib.ExitStack() as session:  # closed at once if the setup raises
            if self.dist.init_process_group(self.device):
                session.callback(self.dist.close)  # only a group this trainer started
            session.enter_context(_seeded_rngs(self.config.seed, self.device))
            self._setup()
            self._session = session.pop_all()
        return self

    def __exit__(self, *exc_info) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.close()

    def _setup(self) -> None:
        from dqi.models import create_model

        config = self.config
        last = self.out / "last.pt"
        if last.is_file() and not config.resume:
            raise ConfigError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        self.labels = read_labels(config.labels, required=dqi_data.REQUIRED_COLUMNS)
        self.split = self._split()
        by_id = self.labels.set_index("frame_id", drop=False)
        train_targets = target_values(by_id.loc[self.split["train"]], config.target, config.labels)
        check_varies(train_targets, config.target, config.labels)
        overrides = config.model_overrides()
        if config.standardize_target:
            overrides = {**target_scale(train_targets), **overrides}  # explicit overrides win
        extras = None
        if config.model == "hybrid":  # the saliency line and head features, fitted on the train frames
            from dqi.training.hybrid import fit_hybrid

            hybrid, extras = fit_hybrid(config, self.labels, self.split["train"], train_targets)
            overrides = {**overrides, **hybrid}
        self.model = create_model(config.model, preset=config.preset, **overrides)
        self.target_mean = float(self.model.config.target_mean)
        self.target_std = float(self.model.config.target_std)
        output = _output_layer(self.model)
        if config.init_output_bias and output is not None:  # the output layer works in standardised units
            with torch.no_grad():
                output.bias.fill_((float(train_targets.mean()) - self.target_mean) / self.target_std)
        # Under DDP: BatchNorm becomes SyncBatchNorm on NCCL, stays per rank on gloo (see dqi.training.distributed).
        self.model, self.network = self.dist.wrap(self.model.to(self.device), self.device)
        prep = self.model.config.preprocess
        self.train_set = dqi_data.DQIDataset(self.labels, prep, self.split["train"], target=config.target,
                                             extras=extras)
        self.val_set = dqi_data.DQIDataset(self.labels, prep, self.split["val"], target=config.target, extras=extras)
        self.weights = torch.from_numpy(lds_weights(self.train_set.targets, config.lds_kernel_size, config.lds_sigma)
                                        if config.lds else np.ones(len(self.train_set), np.float32))
        self.batch_per_rank = config.batch_size // self.dist.world_size
        self.train_sampler = torch.utils.data.DistributedSampler(
            self.train_set, num_replicas=self.dist.world_size, rank=self.dist.rank, shuffle=True, seed=config.seed)
        if config.flip:  # the frame is mirrored before preprocess: pixels and superpixels alike
            self.train_sampler = dqi_data.FlipSampler(self.train_sampler, config.seed)
        self.train_loader = self._loader(self.train_set, self.train_sampler)
        self.val_loader = self._loader(self.val_set, torch.utils.data.DistributedSampler(
            self.val_set, num_replicas=self.dist.world_size, rank=self.dist.rank, shuffle=False))
        self.steps_per_epoch = len(self.train_loader)
        self.total_steps = self.steps_per_epoch * config.epochs
        self.optimizer = self._optimizer()
        self.warmup_steps = min(self.total_steps - 1, round(config.warmup_epochs * self.steps_per_epoch))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, functools.partial(
            lr_factor, total_steps=self.total_steps, lr=config.lr, lr_min=config.lr_min,
            warmup_steps=self.warmup_steps))
        self.amp_dtype = None
        if config.amp:
            self.amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)
        self.start_epoch = 0
        self.best_srcc = -math.inf
        self.best_val_loss = math.inf
        self.history: list[dict] = []
        if config.resume and last.is_file():
            self._load(last)

    def _optimizer(self) -> torch.optim.Optimizer:
        """Adam with weight decay on every parameter (the release's), or AdamW decaying the weight matrices and
        convolution kernels alone (not biases, norms, class tokens, position or index embeddings, 1-d tables)."""
        config = self.config
        if config.optimizer == "adam":
            return torch.optim.Adam(self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        decayed, kept = [], []
        for name, param in self.model.named_parameters():
            matrix = param.ndim >= 2 and param.shape[-1] > 1 and name.rsplit(".", 1)[-1] not in ("cls", "pos", "index")
            (decayed if matrix else kept).append(param)
        groups = [{"params": decayed, "weight_decay": config.weight_decay}, {"params": kept, "weight_decay": 0.0}]
        return torch.optim.AdamW([group for group in groups if group["params"]], lr=config.lr)

    def _split(self) -> dict[str, list[str]]:
        path = self.out / "split.csv"
        if self.config.resume and path.is_file():
            return dqi_data.read_split(path)  # a run from before the three-way split has no test frames
        parts = self.config.split(self.labels["frame_id"].tolist())
        split = {name: list(getattr(parts, name)) for name in ("train", "val", "test")}
        if len(split["train"]) < 1 or len(split["val"]) < 2:
            raise DataError(f"split of {len(self.labels)} frames gives {len(split['train'])} train, "
                            f"{len(split['val'])} validation and {len(split['test'])} test frames; need >= 1 train "
                            "and >= 2 validation frames", self.config.labels)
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
        if not self.dist.main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        dqi_data.write_split(self.out / "split.csv", self.split["train"], self.split["val"], self.split["test"])
        config = {"model_name": self.config.model, "model": self.model.config.to_dict(), "train": self.config.to_dict()}
        write_atomic(self.out / "config.yaml", yaml.safe_dump(config, sort_keys=False))

    def _load(self, path: Path) -> None:
        from dqi.models.checkpoint import load_checkpoint

        checkpoint = load_checkpoint(path)  # weights_only=True; DataError naming the file when corrupt
        missing = [key for key in ("train_config", "optimizer", "scheduler", "scaler", "rng", "epoch", "best_srcc",
                                   "history") if key not in checkpoint]
        if missing:
            raise DataError(f"not a `dqi train` checkpoint, cannot resume: missing {', '.join(missing)}", path)
        changed = self.config.changes_from(checkpoint["train_config"])
        if changed:
            raise ConfigError(f"cannot resume {self.out}: settings differ from the run's: "
                              + ", ".join(f"{key} {old!r} -> {now!r}" for key, (old, now) in sorted(changed.items())))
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
        self.best_val_loss = float(checkpoint.get("best_val_loss", math.inf))
        self.history = [dict(row) for row in checkpoint["history"]]

    def _save(self, name: str, epoch: int, val_metrics: dict) -> None:
        from dqi.models.checkpoint import save_checkpoint

        save_checkpoint(self.out / name, self.model, epoch=epoch, optimizer=self.optimizer.state_dict(),
                        scheduler=self.scheduler.state_dict(), scaler=self.scaler.state_dict(), rng=_rng_state(),
                        train_config=self.config.to_dict(), best_srcc=self.best_srcc,
                        best_val_loss=self.best_val_loss, val_metrics=val_metrics,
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

    def _batch_loss(self, batch: dict) -> torch.Tensor:
        """Mean over a batch (on the device) of each frame's loss times its weight: LDS's, or 1 without `lds`."""
        weights = self.weights[batch["index"].cpu()].to(self.device)
        with torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                            enabled=self.amp_dtype is not None):
            pred = self.network(batch).float()
        return (self._loss(pred, batch["target"]) * weights).mean()

    def _train_epoch(self, epoch: int, bar) -> float:
        self.network.train()
        self.train_sampler.set_epoch(epoch)
        loss_sum = count = 0.0
        for batch in self.train_loader:
            batch = self._to_device(batch)
            loss = self._batch_loss(batch)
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
            loss_sum += float(loss.detach()) * len(batch["target"])
            count += len(batch["target"])
            if bar is not None:
                bar.set_postfix(epoch=f"{epoch + 1}/{self.config.epochs}",
                                loss=f"{loss.item() * self.target_std ** 2:.3g}",
                                lr=f"{self.optimizer.param_groups[0]['lr']:.2e}")
                bar.update(1)
        loss_sum, count = self.dist.sum(loss_sum, count)
        # Per-rank BatchNorm (gloo) ends the epoch with each rank's own running statistics: average
        # them before validation and the checkpoint, so every rank (and last.pt) holds the same ones.
        self.dist.average_batchnorm_stats(self.model)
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

        Outside a session, opens one for itself and closes it on return or on any error.

        Args:
            stop_after_epochs: return after this many epochs of this call (a job under a time
                limit, or a test of `resume`); another `run()` in the same session, or `resume`
                in a later one, continues where it stopped.
        """
        from tqdm import tqdm

        if self._session is None:
            with self:
                return self.run(stop_after_epochs)
        if not self._folder_written:
            self._prepare_folder()
            self.dist.barrier()
            self._folder_written = True
        config = self.config
        if self.start_epoch >= config.epochs:
            if self.dist.main:
                if not (self.out / "summary.json").is_file():  # the run was killed after last.pt, before it
                    self._write_summary(0.0)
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
                    val = {**evaluate(pred, target), "loss": float(np.mean(np.abs(pred - target)))}
                    best = (val["srcc"] > self.best_srcc if config.best_by == "val_srcc"
                            else val["loss"] < self.best_val_loss)
                    self.best_srcc = max(self.best_srcc, val["srcc"])
                    self.best_val_loss = min(self.best_val_loss, val["loss"])
                    self.history.append({"epoch": epoch + 1, "lr": lr, "train_loss": train_loss,
                                         **{f"val_{name}": val[name] for name in METRIC_NAMES},
                                         "val_loss": val["loss"], "seconds": time.perf_counter() - start})
                    # last.pt goes last: a kill before it re-runs this epoch, which gives the same files.
                    write_csv(self.out / "metrics.csv", pd.DataFrame(self.history))
                    if best:
                        self._save("best.pt", epoch + 1, val)
                    self._save("last.pt", epoch + 1, val)
                    bar.write(f"epoch {epoch + 1}/{config.epochs}: loss {train_loss:.4g}  val loss (MAE) "
                              f"{val['loss']:.3g}  srcc {val['srcc']:.3f}  plcc {val['plcc']:.3f}  r2 {val['r2']:.3f}"
                              + ("  (best)" if best else ""))
                self.dist.barrier()
        finally:
            if bar is not None:
                bar.close()
        self.start_epoch = end_epoch
        self.dist.check_replicas(self.model)
        if self.dist.main and end_epoch == config.epochs:
            self._write_summary(time.perf_counter() - run_start)
        return self.out

    def _write_summary(self, seconds: float) -> None:
        history = pd.DataFrame(self.history)
        # the first epoch of the best score, as during the run (a tie never replaced best.pt)
        best = history.loc[history["val_srcc"].idxmax() if self.config.best_by == "val_srcc"
                           else history["val_loss"].idxmin()]
        summary = {"model": self.config.model, "target": self.config.target,
                   "preset": getattr(self.model.config, "preset", None),
                   "parameters": sum(p.numel() for p in self.model.parameters()),
                   "recipe": self.config.recipe, "best_by": self.config.best_by,
                   "epochs": self.config.epochs, "best_epoch": int(best["epoch"]),
                   "best_val": {name: float(best[f"val_{name}"]) for name in METRIC_NAMES},
                   "n_train": len(self.train_set), "n_val": len(self.val_set),
                   "n_test": len(self.split["test"]), "labels": str(self.config.labels),
                   "device": str(self.device), "world_size": self.dist.world_size, "seconds_this_session": seconds}
        write_atomic(self.out / "summary.json", json.dumps(summary, indent=2))  # the "done" marker: last, whole

