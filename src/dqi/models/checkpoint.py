"""Checkpoints that hold the model's config beside its weights, so a model rebuilds from the file alone.

A checkpoint is a dict {"model_name", "config" (plain dict), "state_dict", **extra}; the training
loop adds its own keys (optimizer state, epoch, ...) as `extra`. Files are read with
`torch.load(weights_only=True)`: plain containers, numbers, strings and tensors only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from dqi._util.files import atomic_path, resolve_checkpoint
from dqi.errors import DataError, DQIError
from dqi.errors import checkpoint_refusal as refusal

__all__ = ["save_checkpoint", "load_checkpoint", "load_model", "refusal", "resolve_checkpoint", "CheckpointNetwork"]


def save_checkpoint(path: str | Path, model: nn.Module, **extra) -> Path:
    """Write `model` (its name, config and weights) and `extra` atomically (temp file + os.replace).

    `extra` values must be what `torch.load(weights_only=True)` reads back: tensors, numbers,
    strings, lists and dicts (an optimizer's `state_dict()` is fine).
    """
    path = Path(path)
    reserved = {"model_name", "config", "state_dict"} & set(extra)
    if reserved:
        raise ValueError(f"extra keys {sorted(reserved)} are reserved")
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {"model_name": model.config.name, "config": model.config.to_dict(), "state_dict": state, **extra}
    with atomic_path(path, durable=True) as temp:
        torch.save(payload, temp)
    return path


def load_checkpoint(path_or_run_dir: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """The checkpoint dict, read with weights_only=True; DataError naming the file when it is not one."""
    path = resolve_checkpoint(path_or_run_dir)
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # corrupt zip, pickle refused by weights_only, truncated file ...
        raise DataError(refusal(error), path) from None
    keys = checkpoint if isinstance(checkpoint, dict) else {}
    missing = [k for k in ("model_name", "config", "state_dict") if k not in keys]
    if missing:
        raise DataError(f"not a dqi checkpoint: missing {', '.join(missing)}", path)
    return checkpoint


def load_model(path_or_run_dir: str | Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict]:
    """Rebuild the model of a checkpoint (file or run dir -> RUN/best.pt), weights loaded, in eval mode.

    Returns:
        (model, checkpoint dict).
    """
    from dqi.models import build_model

    path = resolve_checkpoint(path_or_run_dir)
    checkpoint = load_checkpoint(path, map_location)
    try:
        model = build_model(checkpoint["model_name"], checkpoint["config"])
        model.load_state_dict(checkpoint["state_dict"])
    except (DQIError, RuntimeError, TypeError) as error:
        raise DataError(f"checkpoint does not rebuild its model: {error}", path) from error
    model.to(map_location).eval()
    return model, checkpoint


class CheckpointNetwork:
    """A checkpoint's network on numpy batches: what `dqi.inference.runtime.Predictor` runs for a run folder or .pt.

    The runtime finds it by name (`dqi.registry.CHECKPOINT_RUNNER`), so `dqi.inference` never imports this layer.

    Attributes:
        config: the model's config (its `.preprocess`, `.name`, `.preset`; a hybrid's line and head features).
        target: the label column it learned (the checkpoint's train config; "dqi" without one).
    """

    def __init__(self, path: str | Path) -> None:
        self.model, checkpoint = load_model(path)
        self.config = self.model.config
        self.target = str((checkpoint.get("train_config") or {}).get("target", "dqi"))

    def __call__(self, batch: dict[str, np.ndarray], *, residual: bool = False) -> np.ndarray:
        """(B,) float32 of the network on a batch of `dqi.inference.preprocess` arrays; `residual`: a hybrid's
        network part alone (`HybridNet.residual`), without its saliency line."""
        with torch.inference_mode():
            tensors = {key: torch.from_numpy(value) for key, value in batch.items()}
            out = self.model.residual(tensors) if residual else self.model(tensors)
        return out.float().numpy()
