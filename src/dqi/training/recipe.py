"""The training recipes (`--recipe paper|authors|fast`) and the pieces of a recipe that are plain functions:
learning rate, LDS weights, target scale.

`dqi.training.trainer.Trainer` uses them; `dqi.training.train` re-exports them. A recipe is a set of
`TrainConfig` defaults, chosen apart from the architecture preset (docs/spanet.md has the table):
`dqi.training.config.TrainConfig` fills every field left unset (None) from its recipe.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field

import numpy as np

from dqi.errors import ConfigError

__all__ = ["Recipe", "RECIPES", "get_recipe", "cosine_lr", "lds_kernel", "lds_weights", "target_scale"]


@dataclass(frozen=True)
class Recipe:
    """Training settings a recipe gives the `TrainConfig` fields of the same names (docs/spanet.md).

    Attributes:
        epochs, batch_size, lr, lr_min, grad_clip: as in `TrainConfig`.
        optimizer: "adam" (weight decay added to the gradient, as `torch.optim.Adam` and the release do)
            or "adamw" (decoupled weight decay, on weight matrices only: no biases, norms or 1-d tables).
        weight_decay: the optimizer's weight decay.
        warmup_epochs: the learning rate rises linearly over this many epochs before the cosine.
        flip: mirror each training frame left-right with probability 1/2, before its superpixels are computed.
        best_by: "val_srcc" (highest validation SRCC) or "val_loss" (lowest validation loss: the mean
            absolute error in DQI units, the release's evaluation loss) picks `best.pt`.
        model: SPA-NET config defaults (e.g. dropout) for the `spanet` and `vit` models; explicit
            `overrides` win.
    """

    epochs: int
    batch_size: int
    lr: float
    lr_min: float
    grad_clip: float
    optimizer: str = "adam"
    weight_decay: float = 0.0
    warmup_epochs: float = 0.0
    flip: bool = False
    best_by: str = "val_srcc"
    model: dict = field(default_factory=dict)


RECIPES: dict[str, Recipe] = {
    # The paper's text ("SPA-NET" results section); clipping at 1 is ours (the paper names none).
    "paper": Recipe(epochs=50, batch_size=16, lr=2e-5, lr_min=1e-6, grad_clip=1.0),
    # The release (CeZh/Camera_Perception_Quality at 22a6e61): Adam(weight_decay=5e-4), horizontal flip,
    # clip_grad_norm_ 100, best_loss_total.pt by the lowest mean absolute validation error, dropout 0.1 on
    # the embeddings and 0.2 in the head. Its cosine was re-created every epoch with eta_min = the base
    # rate, so its rate never moved; here it is the cosine it meant, 2e-5 -> 1e-6 over the run.
    "authors": Recipe(epochs=50, batch_size=16, lr=2e-5, lr_min=1e-6, grad_clip=100.0, weight_decay=5e-4,
                      flip=True, best_by="val_loss", model={"embedding_dropout": 0.1, "head_dropout": 0.2}),
    # What a 2-core CPU trains well from scratch in minutes (docs/spanet.md, the ablation on the demo world).
    "fast": Recipe(epochs=6, batch_size=16, lr=1e-3, lr_min=1e-5, grad_clip=1.0, optimizer="adamw",
                   weight_decay=0.05, warmup_epochs=1.0, flip=True),
}

OPTIMIZERS = ("adam", "adamw")
BEST_BY = ("val_srcc", "val_loss")


def get_recipe(name: str) -> Recipe:
    """The recipe called `name`; ConfigError with the close matches otherwise."""
    if name not in RECIPES:
        close = difflib.get_close_matches(str(name), list(RECIPES), n=2)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ConfigError(f"unknown recipe {name!r}{hint}; known: {', '.join(RECIPES)}")
    return RECIPES[name]


def cosine_lr(step: int, total_steps: int, lr: float, lr_min: float, warmup_steps: int = 0) -> float:
    """Learning rate of optimizer step `step` (0-based) of `total_steps`: `lr` at the first, `lr_min` at the last.

    With `warmup_steps` W > 0, steps 0 .. W - 1 rise linearly, lr / (W + 1) to lr * W / (W + 1), and the
    cosine runs over the steps after them (`lr` at step W).
    """
    if step < warmup_steps:
        return lr * (step + 1) / (warmup_steps + 1)
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps - 1)
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def lr_factor(step: int, total_steps: int, lr: float, lr_min: float, warmup_steps: int = 0) -> float:
    """`cosine_lr` as a multiple of `lr` (what `torch.optim.lr_scheduler.LambdaLR` wants)."""
    return cosine_lr(step, total_steps, lr, lr_min, warmup_steps) / lr


def lds_kernel(kernel_size: int = 5, sigma: float = 2.0) -> np.ndarray:
    """The Gaussian LDS window of the DIR code: `gaussian_filter1d` of a unit impulse, scaled to peak 1.

    `scipy.ndimage.gaussian_filter1d` (truncate 4: taps out to round(4 sigma)) of `kernel_size` samples,
    all 0 but the middle one, with its default "reflect" edges (the sequence mirrored about its ends,
    d c b a | a b c d | d c b a, repeated as far as the taps reach). The mirrored impulses add to the
    ends, so 5 bins at sigma 2 give [0.858, 0.946, 1, 0.946, 0.858], not the Gaussian's own
    [0.607, 0.882, 1, 0.882, 0.607].

    Returns:
        float64 (kernel_size,), symmetric, maximum 1.
    """
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be odd and positive, got {kernel_size}")
    radius = int(4.0 * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1)
    taps = np.exp(-0.5 * (offsets / sigma) ** 2)
    # Index of the input sample that position i + offset reads under "reflect": period 2 * kernel_size.
    reached = np.mod(np.arange(kernel_size)[:, None] + offsets[None, :], 2 * kernel_size)
    reached = np.where(reached >= kernel_size, 2 * kernel_size - 1 - reached, reached)
    window = (taps[None, :] * (reached == kernel_size // 2)).sum(axis=1)
    return window / window.max()


def lds_weights(targets: np.ndarray, kernel_size: int = 5, sigma: float = 2.0, max_target: int = 101) -> np.ndarray:
    """Label-distribution smoothing weights as the DIR code computes them (Yang et al., "Delving into Deep
    Imbalanced Regression", 2021; its "sqrt_inv" re-weighting with LDS, the option the authors' BDD100K
    config switches on with `max_target: 101`).

    Each target falls in bin `int(target)` (truncated), clamped to [0, max_target - 1]: bins start at 0
    whatever the smallest target, and DQI 100 and above share the last bin. The square roots of the
    `max_target` bin counts are convolved with `lds_kernel(kernel_size, sigma)`, bins beyond either end
    counting 0 (`scipy.ndimage.convolve1d(..., mode="constant")`), so the window never shifts, however
    few bins there are. A sample weighs the inverse of its bin's smoothed value, scaled so the weights
    average 1 over the samples; targets that are all alike all weigh 1.

    Args:
        targets: (N,) training DQI.
        kernel_size, sigma: the window (odd size, in bins).
        max_target: the number of bins.

    Returns:
        float32 (N,) weights, mean 1.
    """
    targets = np.asarray(targets, np.float64).reshape(-1)
    if max_target < 1:
        raise ValueError(f"max_target must be >= 1, got {max_target}")
    bins = np.clip(np.trunc(targets), 0, max_target - 1).astype(np.int64)
    counts = np.bincount(bins, minlength=max_target).astype(np.float64)
    half = kernel_size // 2
    # Zero padding, then only the positions where the whole window lies on the padded array: one per bin.
    smoothed = np.convolve(np.pad(np.sqrt(counts), half), lds_kernel(kernel_size, sigma), mode="valid")
    weights = 1.0 / smoothed[bins]
    return (weights * (len(weights) / weights.sum())).astype(np.float32)


def target_scale(targets: np.ndarray) -> dict[str, float]:
    """{"target_mean", "target_std"} of training targets (population std; 1 when they are all equal)."""
    targets = np.asarray(targets, np.float64)
    std = float(targets.std()) if len(targets) > 1 else 0.0
    return {"target_mean": float(targets.mean()), "target_std": std if std > 1e-6 else 1.0}
