"""Failure-flagging metrics against scikit-learn, and their bootstrap intervals."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score, roc_curve

from dqi.errors import DataError
from dqi.monitor.flagging import assess, auroc_gain, bootstrap, flag_metrics


@pytest.mark.parametrize("seed", range(5))
def test_auroc_auprc_and_fpr_at_95_tpr_match_sklearn(seed):
    rng = np.random.default_rng(seed)
    failing = rng.random(300) < 0.3
    score = rng.normal(size=300) - 1.2 * failing
    score[:40] = np.round(score[:40])  # ties
    metrics = flag_metrics(score, failing)
    assert metrics["auroc"] == pytest.approx(roc_auc_score(failing, -score), abs=1e-12)
    assert metrics["auprc"] == pytest.approx(average_precision_score(failing, -score), abs=1e-12)
    fpr, tpr, _ = roc_curve(failing, -score)
    assert metrics["fpr_at_95tpr"] == pytest.approx(fpr[np.flatnonzero(tpr >= 0.95)[0]], abs=1e-12)
    # the 5 % operating point: within budget, and the most failing frames caught within it
    alarms = score < metrics["threshold_at_5fpr"]
    assert alarms[~failing].mean() <= 0.05
    assert alarms[failing].mean() == pytest.approx(metrics["tpr_at_5fpr"])
    assert metrics["tpr_at_5fpr"] == pytest.approx(tpr[fpr <= 0.05].max(), abs=1e-12)


def test_a_perfect_score_and_a_useless_one():
    failing = np.array([True, True, False, False, False])
    perfect = flag_metrics([0.1, 0.2, 0.8, 0.9, 1.0], failing)
    assert perfect["auroc"] == 1.0 and perfect["auprc"] == 1.0 and perfect["fpr_at_95tpr"] == 0.0
    constant = flag_metrics([0.5] * 5, failing)
    assert constant["auroc"] == 0.5 and constant["fpr_at_95tpr"] == 1.0
    with pytest.raises(DataError):
        flag_metrics([0.1, 0.2], [True, True])


def test_bootstrap_intervals_cover_the_estimate_and_are_seeded():
    rng = np.random.default_rng(0)
    failing = rng.random(200) < 0.4
    score = rng.normal(size=200) - failing
    estimate = flag_metrics(score, failing)["auroc"]
    low, high = bootstrap(score, failing, resamples=300, seed=1)["auroc"]
    assert low < estimate < high and high - low < 0.2
    assert bootstrap(score, failing, resamples=50, seed=1) == bootstrap(score, failing, resamples=50, seed=1)
    assert bootstrap(score, failing, resamples=50, seed=1) != bootstrap(score, failing, resamples=50, seed=2)


def test_assess_on_a_table_worked_by_hand():
    # failing frames score 1 and 3, passing ones 2, 4, 5, 6: of the 8 (failing, passing) pairs the failing
    # frame scores lower in 7, so AUROC = 7/8; ranked by score, alarms hit at 1 (precision 1, recall 1/2)
    # and 3 (precision 2/3, recall 1): AP = 1/2 + 2/3 * 1/2 = 5/6; catching both alarms 1, 2, 3: one false
    # alarm of four (0.25); within 5 % false alarms only the frame at 1 is alarmed (half the failing ones).
    score = np.array([1.0, 2, 3, 4, 5, 6])
    f1 = np.array([0.1, 0.6, 0.3, 0.7, 0.8, 0.9])
    recall = np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.2])
    row = assess(score, score * 10, f1, {"f1": f1 < 0.5, "recall": recall < 0.5, "none": f1 < 0}, resamples=100)
    assert row["n"] == 6 and row["n_failing"] == 2 and row["n_failing_recall"] == 1
    assert row["auroc"] == pytest.approx(7 / 8) and row["auprc"] == pytest.approx(5 / 6)
    assert row["fpr_at_95tpr"] == pytest.approx(0.25) and row["tpr_at_5fpr"] == pytest.approx(0.5)
    assert row["srcc_target"] == pytest.approx(1.0) and row["plcc_target"] == pytest.approx(1.0)
    # f1 ranks 1 3 2 4 5 6 against scores 1 2 3 4 5 6: rho = 1 - 6 * 2 / (6 * 35)
    assert row["srcc_f1"] == pytest.approx(1 - 12 / 210)
    assert row["srcc_f1_lo"] <= row["srcc_f1"] <= row["srcc_f1_hi"]
    assert row["auroc_lo"] <= row["auroc"] <= row["auroc_hi"]
    # the frame that fails by recall scores highest: every pair is wrong
    assert row["auroc_recall"] == 0.0 and row["fpr_at_95tpr_recall"] == 1.0
    assert np.isnan(row["auroc_none"]) and row["n_failing_none"] == 0  # no failing frame: no ROC, no error


def test_auroc_gain_is_the_paired_difference_of_two_aurocs():
    rng = np.random.default_rng(3)
    failing = rng.random(300) < 0.3
    quality = np.where(failing, 0.3, 0.7) + rng.normal(0, 0.25, 300)
    baseline = quality + rng.normal(0, 0.3, 300)  # the same signal, noisier
    better = quality + rng.normal(0, 0.05, 300)
    gain = auroc_gain(better, baseline, failing, resamples=300, seed=0)
    expected = roc_auc_score(failing, -better) - roc_auc_score(failing, -baseline)
    assert gain["auroc_gain"] == pytest.approx(expected, abs=1e-12) and expected > 0.05
    assert gain["auroc_gain_lo"] < gain["auroc_gain"] < gain["auroc_gain_hi"]
    # paired: the shared part of the two scores cancels, so the interval of the difference is narrower than
    # the two unpaired intervals suggest
    (lo_a, hi_a), (lo_b, hi_b) = (bootstrap(s, failing, resamples=300, seed=0, names=("auroc",))["auroc"]
                                  for s in (better, baseline))
    assert gain["auroc_gain_hi"] - gain["auroc_gain_lo"] < (hi_a - lo_a) + (hi_b - lo_b)
    same = auroc_gain(baseline, baseline, failing, resamples=50, seed=0)
    assert same == {"auroc_gain": 0.0, "auroc_gain_lo": 0.0, "auroc_gain_hi": 0.0}
    assert auroc_gain(better, baseline, failing, resamples=50, seed=1) == \
        auroc_gain(better, baseline, failing, resamples=50, seed=1)
    with pytest.raises(DataError, match="failing and passing"):
        auroc_gain(better, baseline, np.zeros(300, bool))
    with pytest.raises(DataError, match="one length"):
        auroc_gain(better[:10], baseline, failing)
