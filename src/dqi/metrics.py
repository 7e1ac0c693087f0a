"""Regression metrics of a DQI predictor: R2, SRCC, PLCC, KRCC and RMSE (paper section "SPA-NET").

`evaluate(pred, target)` is the one entry point; `intervals(pred, target)` gives percentile bootstrap
intervals of its metrics over resampled frames, `paired_difference(a, b, target)` the interval of how much
better one prediction does than another on the same resampled frames. R2 is `1 - RSS/TSS` with TSS taken around the mean
of the *targets*; the authors' released code called `r2_score(pred, target)`, which measures the
targets against the predictions' spread instead, a different and wrong number.

Degenerate inputs are defined rather than NaN, so a training log never breaks on them:
- a constant prediction or a constant target has no rank or linear association that could be
  shown: SRCC, PLCC and KRCC are 0.0 (scipy returns NaN with a warning);
- constant targets (TSS = 0): R2 is 1.0 when the predictions equal them exactly, else 0.0
  (the convention of scikit-learn's `r2_score`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

METRIC_NAMES: tuple[str, ...] = ("r2", "srcc", "plcc", "krcc", "rmse")


def _as_vector(values, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 2 and 1 in array.shape:
        array = array.reshape(-1)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a vector of shape (N,), got shape {array.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} has {int(bad.sum())} non-finite values (NaN or inf), the first at index {first}: "
                         f"{array[first]}")
    return array


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    denominator = math.sqrt(float(np.dot(a, a)) * float(np.dot(b, b)))
    if denominator == 0.0:
        return 0.0
    return float(np.clip(np.dot(a, b) / denominator, -1.0, 1.0))


def _is_constant(values: np.ndarray) -> bool:
    return bool(values.max() == values.min())


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho of two (N,) float vectors: Pearson's r of their ranks (ties averaged); 0 when one is constant."""
    return _pearson(stats.rankdata(a), stats.rankdata(b))


def r2(pred: np.ndarray, target: np.ndarray) -> float:
    """Coefficient of determination `1 - RSS/TSS`, TSS around the mean of `target`."""
    rss = float(np.sum((target - pred) ** 2))
    tss = float(np.sum((target - target.mean()) ** 2))
    if tss == 0.0:
        return 1.0 if rss == 0.0 else 0.0
    return 1.0 - rss / tss


def evaluate(pred, target) -> dict[str, float]:
    """Score predictions against targets.

    Args:
        pred: (N,) predicted DQI, any real scale.
        target: (N,) target DQI, the same scale; N >= 2.

    Returns:
        dict with keys `r2`, `srcc` (Spearman), `plcc` (Pearson), `krcc` (Kendall tau-b) and `rmse`
        (in the units of the targets), each a Python float. See the module docstring for constant inputs.

    Raises:
        ValueError: non-finite values, lengths that differ, fewer than 2 values or a non-vector shape.
    """
    pred = _as_vector(pred, "pred")
    target = _as_vector(target, "target")
    if len(pred) != len(target):
        raise ValueError(f"pred and target differ in length: {len(pred)} vs {len(target)}")
    if len(pred) < 2:
        raise ValueError(f"need at least 2 values to score, got {len(pred)}")
    constant = _is_constant(pred) or _is_constant(target)
    if constant:
        srcc = plcc = krcc = 0.0
    else:
        plcc = _pearson(pred, target)
        srcc = spearman(pred, target)
        krcc = float(stats.kendalltau(pred, target, variant="b").statistic)
    return {
        "r2": r2(pred, target),
        "srcc": srcc,
        "plcc": plcc,
        "krcc": krcc,
        "rmse": math.sqrt(float(np.mean((pred - target) ** 2))),
    }


def format_table(rows: dict[str, dict[str, float]], names: tuple[str, ...] = METRIC_NAMES) -> str:
    """A markdown table: one row per entry of `rows` (name -> metrics), one column per metric."""
    header = "| | " + " | ".join(name.upper() for name in names) + " |"
    lines = [header, "|---" * (len(names) + 1) + "|"]
    for label, metrics in rows.items():
        lines.append(f"| {label} | " + " | ".join(f"{metrics[name]:.3f}" for name in names) + " |")
    return "\n".join(lines)


def _check_names(names: tuple[str, ...]) -> None:
    unknown = sorted(set(names) - set(METRIC_NAMES))
    if unknown:
        raise ValueError(f"unknown metrics {unknown}; known: {', '.join(METRIC_NAMES)}")


def _resampled(preds: list[np.ndarray], target: np.ndarray, names: tuple[str, ...], resamples: int,
               seed: int) -> list[dict[str, list[float]]]:
    """Each prediction's metrics on the same `resamples` draws of frames (with replacement, seeded)."""
    rng = np.random.default_rng(seed)
    draws = [{name: [] for name in names} for _ in preds]
    fast = {"srcc": spearman, "r2": r2, "plcc": lambda a, b: 0.0 if _is_constant(a) or _is_constant(b)
            else _pearson(a, b), "rmse": lambda a, b: math.sqrt(float(np.mean((a - b) ** 2)))}
    every = not all(name in fast for name in names)  # a metric only `evaluate` computes (KRCC)
    for _ in range(resamples):
        pick = rng.integers(0, len(target), len(target))
        b = target[pick]
        for pred, draw in zip(preds, draws):
            a = pred[pick]
            scored = evaluate(a, b) if every else None
            for name in names:
                draw[name].append(fast[name](a, b) if scored is None else scored[name])
    return draws


def intervals(pred, target, *, names: tuple[str, ...] = ("r2", "srcc", "plcc"), resamples: int = 1000,
              seed: int = 0, level: float = 0.95) -> dict[str, tuple[float, float]]:
    """Percentile bootstrap intervals of `evaluate`'s metrics: frames drawn with replacement, `resamples` times.

    Args:
        pred, target: as `evaluate` (N >= 3 for an interval).
        names: metrics of `METRIC_NAMES` to bound.
        resamples, seed: the resampling (seeded: the same call gives the same bounds); 0 resamples or
            fewer than 3 frames give NaN bounds. A resample whose predictions or targets are constant
            scores as `evaluate` defines it (0 correlation).
        level: the interval's coverage.

    Returns:
        name -> (low, high).
    """
    pred = _as_vector(pred, "pred")
    target = _as_vector(target, "target")
    _check_names(names)
    if len(pred) != len(target):
        raise ValueError(f"pred and target differ in length: {len(pred)} vs {len(target)}")
    if resamples <= 0 or len(pred) < 3:
        return {name: (float("nan"), float("nan")) for name in names}
    (draws,) = _resampled([pred], target, names, resamples, seed)
    tail = 100.0 * (1.0 - level) / 2.0
    return {name: (float(np.percentile(values, tail)), float(np.percentile(values, 100.0 - tail)))
            for name, values in draws.items()}


def paired_difference(pred_a, pred_b, target, *, names: tuple[str, ...] = ("r2", "srcc", "plcc"),
                      resamples: int = 1000, seed: int = 0, level: float = 0.95) -> dict[str, tuple[float, ...]]:
    """How much better `pred_a` follows `target` than `pred_b` on the same frames, with a paired interval.

    Both predictions are scored on the same resampled frames in every draw, so what the two share (the
    frames' difficulty) cancels: the interval of the difference is far narrower than the two `intervals`
    side by side, and an ablation row can be called better or worse from it.

    Args:
        pred_a, pred_b: (N,) two predictions of the same frames, in the order of `target`.
        target, names, resamples, seed, level: as `intervals`.

    Returns:
        name -> (metric(a) - metric(b), low, high); NaN bounds under 3 frames or 0 resamples.
    """
    pred_a, pred_b = _as_vector(pred_a, "pred_a"), _as_vector(pred_b, "pred_b")
    target = _as_vector(target, "target")
    _check_names(names)
    if not len(pred_a) == len(pred_b) == len(target):
        raise ValueError(f"pred_a, pred_b and target differ in length: {len(pred_a)}, {len(pred_b)}, {len(target)}")
    first, second = evaluate(pred_a, target), evaluate(pred_b, target)
    if resamples <= 0 or len(target) < 3:
        return {name: (first[name] - second[name], float("nan"), float("nan")) for name in names}
    draws_a, draws_b = _resampled([pred_a, pred_b], target, names, resamples, seed)
    tail = 100.0 * (1.0 - level) / 2.0
    result = {}
    for name in names:
        gaps = np.asarray(draws_a[name]) - np.asarray(draws_b[name])
        result[name] = (first[name] - second[name], float(np.percentile(gaps, tail)),
                        float(np.percentile(gaps, 100.0 - tail)))
    return result
