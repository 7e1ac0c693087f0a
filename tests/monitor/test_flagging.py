"""Failure-flagging metrics against scikit-learn, and their bootstrap intervals."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score, roc_curve

from dqi.errors import DataError
from dqi.monitor.flagging import bootstrap, flag_metrics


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
