"""The pieces of the training recipe that are plain functions: learning rate, LDS weights, target scale.

`dqi.training.trainer.Trainer` uses them; `dqi.training.train` re-exports them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["cosine_lr", "lds_kernel", "lds_weights", "target_scale"]


def cosine_lr(step: int, total_steps: int, lr: float, lr_min: float) -> float:
    """Learning rate of optimizer step `step` (0-based) of `total_steps`: `lr` at the first, `lr_min` at the last."""
    progress = step / max(1, total_steps - 1)
    return lr_min + (lr - lr_min) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def lr_factor(step: int, total_steps: int, lr: float, lr_min: float) -> float:
    """`cosine_lr` as a multiple of `lr` (what `torch.optim.lr_scheduler.LambdaLR` wants)."""
    return cosine_lr(step, total_steps, lr, lr_min) / lr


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
