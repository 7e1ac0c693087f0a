"""How well a per-frame score flags the frames where the detector fails: torch-free.

A predictor of detection quality raises an alarm when its score is LOW. With `failing` the frames
whose real accuracy is bad (e.g. per-frame F1 < 0.5), `flag_metrics(score, failing)` gives

- `auroc`: area under the ROC of (false-alarm rate, detection rate), ties counted half
  (= `sklearn.metrics.roc_auc_score(failing, -score)`);
- `auprc`: average precision of the alarms, sum over thresholds of (R_n - R_n-1) P_n
  (= `sklearn.metrics.average_precision_score(failing, -score)`);
- `fpr_at_95tpr`: the false-alarm rate of the highest threshold that catches >= 95 % of failing frames;
- `threshold_at_5fpr`, `tpr_at_5fpr`: the operating point of at most 5 % false alarms (the largest
  threshold within that budget) and the share of failing frames it catches.

`bootstrap(score, failing, ...)` gives percentile intervals of each by resampling frames (seeded);
`flag_summary` both at once. `auroc_gain(score, baseline, failing)` is the paired comparison of two scores
of the same frames: AUROC(score) - AUROC(baseline) with a percentile interval over resamplings that draw
the same frames for both (narrower than comparing two unpaired intervals, which overlap far more often).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from dqi.errors import DataError

__all__ = ["FLAG_METRICS", "FLAG_INTERVALS", "roc_table", "auroc", "flag_metrics", "bootstrap", "flag_summary",
           "auroc_gain", "assess"]

FLAG_METRICS = ("auroc", "auprc", "fpr_at_95tpr", "threshold_at_5fpr", "tpr_at_5fpr")
#: the metrics `flag_summary` gives intervals of
FLAG_INTERVALS = ("auroc", "auprc", "fpr_at_95tpr", "tpr_at_5fpr")


def _curve(score: np.ndarray, failing: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, alarms, tp) of every distinct threshold, ascending: numpy alone, for the bootstrap's loop."""
    values = np.unique(score)  # sorted
    spread = float(values[-1] - values[0])
    # Below every value (no alarm), between neighbours, above every value (all alarmed).
    thresholds = np.concatenate([values[:1], (values[:-1] + values[1:]) / 2,
                                 values[-1:] + max(1e-6, 1e-3 * spread)])
    order = np.argsort(score, kind="stable")
    sorted_score, sorted_failing = score[order], failing[order]
    alarms = np.searchsorted(sorted_score, thresholds, side="left")  # frames with score < t
    tp = np.concatenate([[0], np.cumsum(sorted_failing)])[alarms]
    return thresholds, alarms, tp


def _counts(failing: np.ndarray) -> tuple[int, int]:
    n_bad, n_good = int(failing.sum()), int((~failing).sum())
    if n_bad == 0 or n_good == 0:
        raise DataError(f"ROC needs bad and good frames; got {n_bad} bad and {n_good} good")
    return n_bad, n_good


def roc_table(pred_dqi: np.ndarray, bad: np.ndarray) -> pd.DataFrame:
    """The operating point of every distinct threshold (alarm when pred_dqi < threshold), ascending.

    Args:
        pred_dqi: (N,) predicted DQI.
        bad: (N,) bool, True for frames of bad detection quality; both classes must occur.

    Returns:
        columns threshold, alarms, tp, fp, fn, tn, false_alarm_rate, detection_rate, missed_frame_rate.
    """
    pred = np.asarray(pred_dqi, np.float64)
    bad = np.asarray(bad, bool)
    n_bad, n_good = _counts(bad)
    thresholds, alarms, tp = _curve(pred, bad)
    fp = alarms - tp
    return pd.DataFrame({"threshold": thresholds, "alarms": alarms, "tp": tp, "fp": fp, "fn": n_bad - tp,
                         "tn": n_good - fp, "false_alarm_rate": fp / n_good, "detection_rate": tp / n_bad,
                         "missed_frame_rate": 1.0 - tp / n_bad})


def auroc(table: pd.DataFrame) -> float:
    """Area under the ROC of `roc_table` (trapezoids: ties between a bad and a good frame count half)."""
    return _area(table["false_alarm_rate"].to_numpy(np.float64), table["detection_rate"].to_numpy(np.float64))


def _area(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2))


def _checked(score, failing) -> tuple[np.ndarray, np.ndarray]:
    score = np.asarray(score, np.float64)
    failing = np.asarray(failing, bool)
    if score.ndim != 1 or score.shape != failing.shape:
        raise DataError(f"score {score.shape} and failing {failing.shape} must be vectors of one length")
    if not np.isfinite(score).all():
        raise DataError("scores must be finite")
    return score, failing


def average_precision(score: np.ndarray, failing: np.ndarray) -> float:
    """Average precision of alarms raised below a threshold (higher score = better frame)."""
    order = np.argsort(score, kind="stable")  # most alarming first
    sorted_score, hits = score[order], failing[order]
    # one operating point per distinct score: the last index of each run of ties
    last = np.r_[np.flatnonzero(np.diff(sorted_score) != 0), len(score) - 1]
    tp = np.cumsum(hits)[last]
    alarms = last + 1
    recall = tp / max(1, int(failing.sum()))
    precision = tp / alarms
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def flag_metrics(score, failing, *, target_tpr: float = 0.95, target_fpr: float = 0.05) -> dict[str, float]:
    """The `FLAG_METRICS` of a score (N,) against failing frames (N,) bool; both classes must occur."""
    score, failing = _checked(score, failing)
    n_bad, n_good = _counts(failing)
    thresholds, alarms, tp = _curve(score, failing)
    fpr, tpr = (alarms - tp) / n_good, tp / n_bad
    caught = np.flatnonzero(tpr >= target_tpr - 1e-12)
    within = np.flatnonzero(fpr <= target_fpr + 1e-12)[-1]  # the first row (no alarm) always qualifies
    return {"auroc": _area(fpr, tpr), "auprc": average_precision(score, failing),
            "fpr_at_95tpr": float(fpr[caught[0]]), "threshold_at_5fpr": float(thresholds[within]),
            "tpr_at_5fpr": float(tpr[within])}


def bootstrap(score, failing, *, resamples: int = 1000, seed: int = 0, level: float = 0.95,
              names: tuple[str, ...] = ("auroc", "auprc", "fpr_at_95tpr")) -> dict[str, tuple[float, float]]:
    """Percentile intervals of `names` over `resamples` resamplings of the frames with replacement.

    Resamples that happen to hold only one class are drawn again (they have no ROC).
    """
    score, failing = _checked(score, failing)
    if failing.all() or not failing.any():
        raise DataError("bootstrap needs failing and passing frames")
    rng = np.random.default_rng(seed)
    values: dict[str, list[float]] = {name: [] for name in names}
    n = len(score)
    while len(values[names[0]]) < resamples:
        pick = rng.integers(0, n, n)
        if failing[pick].all() or not failing[pick].any():
            continue
        metrics = flag_metrics(score[pick], failing[pick])
        for name in names:
            values[name].append(metrics[name])
    tail = 100 * (1 - level) / 2
    return {name: (float(np.percentile(v, tail)), float(np.percentile(v, 100 - tail))) for name, v in values.items()}


def _auroc(score: np.ndarray, failing: np.ndarray) -> float:
    n_bad, n_good = _counts(failing)
    _, alarms, tp = _curve(score, failing)
    return _area((alarms - tp) / n_good, tp / n_bad)


def auroc_gain(score, baseline, failing, *, resamples: int = 1000, seed: int = 0, level: float = 0.95
               ) -> dict[str, float]:
    """How much better `score` flags the failing frames than `baseline` on the same frames (both (N,),
    higher = better frame): {"auroc_gain", "auroc_gain_lo", "auroc_gain_hi"}, the difference of the two AUROCs
    and its paired percentile interval (each resample draws the same frames for both; one with a single class
    is drawn again). `resamples` 0: no interval (NaN)."""
    score, failing = _checked(score, failing)
    baseline, _ = _checked(baseline, failing)
    if failing.all() or not failing.any():
        raise DataError("an AUROC needs failing and passing frames")
    gain = _auroc(score, failing) - _auroc(baseline, failing)
    if resamples <= 0:
        return {"auroc_gain": gain, "auroc_gain_lo": float("nan"), "auroc_gain_hi": float("nan")}
    rng = np.random.default_rng(seed)
    values: list[float] = []
    n = len(score)
    while len(values) < resamples:
        pick = rng.integers(0, n, n)
        if failing[pick].all() or not failing[pick].any():
            continue
        values.append(_auroc(score[pick], failing[pick]) - _auroc(baseline[pick], failing[pick]))
    tail = 100 * (1 - level) / 2
    return {"auroc_gain": gain, "auroc_gain_lo": float(np.percentile(values, tail)),
            "auroc_gain_hi": float(np.percentile(values, 100 - tail))}


def flag_summary(score, failing, *, resamples: int = 1000, seed: int = 0, level: float = 0.95) -> dict[str, float]:
    """`flag_metrics` with `bootstrap` intervals: each of `FLAG_INTERVALS` gets `<name>_lo`, `<name>_hi`.

    `resamples` 0: no intervals (NaN). Both classes must occur among the frames.
    """
    metrics = flag_metrics(score, failing)
    intervals = bootstrap(score, failing, resamples=resamples, seed=seed, level=level, names=FLAG_INTERVALS) \
        if resamples > 0 else {name: (float("nan"), float("nan")) for name in FLAG_INTERVALS}
    for name, (low, high) in intervals.items():
        metrics[f"{name}_lo"], metrics[f"{name}_hi"] = low, high
    return metrics


def assess(score, target, f1, failing: dict[str, np.ndarray], *, resamples: int = 1000, seed: int = 0
           ) -> dict[str, float]:
    """One predictor on one test set: how its score follows its own target and F1, and how it flags failures.

    Args:
        score: (N,) the predictor's output (higher = better frame).
        target: (N,) the label it learned (DQI, F1, ...); f1: (N,) per-frame F1.
        failing: kind -> (N,) bool, the frames counted as failing; the first kind's metrics have no
            suffix (`auroc`), the others `_<kind>` (`auroc_recall`).
        resamples, seed: the bootstrap of the 95 % intervals (0: none).

    Returns:
        n, srcc_target, plcc_target, srcc_f1 (with srcc_f1_lo, srcc_f1_hi), plcc_f1, and per kind
        n_failing, the `FLAG_METRICS` and the `FLAG_INTERVALS` bounds; NaN where a kind has frames of
        one class only (no ROC).
    """
    from dqi.metrics import evaluate, intervals

    score = np.asarray(score, np.float64)
    row: dict[str, float] = {"n": float(len(score))}
    for name, truth in (("target", target), ("f1", f1)):
        metrics = evaluate(score, np.asarray(truth, np.float64))
        row[f"srcc_{name}"], row[f"plcc_{name}"] = metrics["srcc"], metrics["plcc"]
    row["srcc_f1_lo"], row["srcc_f1_hi"] = intervals(score, np.asarray(f1, np.float64), names=("srcc",),
                                                     resamples=resamples, seed=seed)["srcc"]
    for index, (kind, mask) in enumerate(failing.items()):
        suffix = "" if index == 0 else f"_{kind}"
        mask = np.asarray(mask, bool)
        row[f"n_failing{suffix}"] = float(mask.sum())
        both = mask.any() and not mask.all()
        metrics = flag_summary(score, mask, resamples=resamples, seed=seed) if both else \
            {name: float("nan") for name in (*FLAG_METRICS, *(f"{n}_{end}" for n in FLAG_INTERVALS
                                                               for end in ("lo", "hi")))}
        row.update({f"{name}{suffix}": value for name, value in metrics.items()})
    return row
