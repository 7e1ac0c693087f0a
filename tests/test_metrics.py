"""dqi.metrics against scipy.stats and scikit-learn, plus a plain O(N^2) Kendall tau-b."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import stats
from sklearn.metrics import mean_squared_error, r2_score

from dqi.metrics import METRIC_NAMES, evaluate, format_table


def _kendall_tau_b(x: np.ndarray, y: np.ndarray) -> float:
    concordant = discordant = ties_x = ties_y = 0
    for i, j in itertools.combinations(range(len(x)), 2):
        dx, dy = np.sign(x[i] - x[j]), np.sign(y[i] - y[j])
        if dx == 0 and dy == 0:
            continue
        if dx == 0:
            ties_x += 1
        elif dy == 0:
            ties_y += 1
        elif dx == dy:
            concordant += 1
        else:
            discordant += 1
    pairs = concordant + discordant
    return (concordant - discordant) / math.sqrt((pairs + ties_x) * (pairs + ties_y))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("ties", [False, True])
def test_matches_scipy_and_sklearn(seed, ties):
    rng = np.random.default_rng(seed)
    target = rng.normal(60, 15, 200)
    pred = 0.7 * target + rng.normal(10, 8, 200)
    if ties:  # DQI labels are often rounded; ranks then have ties
        target, pred = np.round(target / 5) * 5, np.round(pred / 5) * 5
    got = evaluate(pred, target)
    assert set(got) == set(METRIC_NAMES)
    assert got["r2"] == pytest.approx(r2_score(target, pred), abs=1e-12)
    assert got["rmse"] == pytest.approx(math.sqrt(mean_squared_error(target, pred)), abs=1e-12)
    assert got["plcc"] == pytest.approx(stats.pearsonr(pred, target).statistic, abs=1e-12)
    assert got["srcc"] == pytest.approx(stats.spearmanr(pred, target).statistic, abs=1e-12)
    assert got["krcc"] == pytest.approx(stats.kendalltau(pred, target).statistic, abs=1e-12)


def test_kendall_against_plain_implementation():
    rng = np.random.default_rng(5)
    target = np.round(rng.normal(0, 2, 60))
    pred = np.round(target + rng.normal(0, 1.5, 60))
    assert evaluate(pred, target)["krcc"] == pytest.approx(_kendall_tau_b(pred, target), abs=1e-12)


def test_r2_uses_target_variance_not_prediction_variance():
    target = np.array([0.0, 10.0, 20.0, 30.0])
    pred = np.array([5.0, 10.0, 15.0, 20.0])
    # 1 - RSS/TSS around the target mean: RSS = 25+0+25+100 = 150, TSS = 500.
    assert evaluate(pred, target)["r2"] == pytest.approx(1 - 150 / 500)
    # The released code's argument order gives a different value.
    assert evaluate(pred, target)["r2"] != pytest.approx(r2_score(pred, target))


def test_perfect_and_reversed():
    target = np.arange(10.0)
    assert evaluate(target, target) == pytest.approx({"r2": 1.0, "srcc": 1.0, "plcc": 1.0, "krcc": 1.0, "rmse": 0.0})
    reversed_metrics = evaluate(target[::-1], target)
    assert reversed_metrics["srcc"] == pytest.approx(-1.0)
    assert reversed_metrics["krcc"] == pytest.approx(-1.0)


def test_constant_inputs_are_defined():
    target = np.array([1.0, 2.0, 3.0])
    constant_pred = evaluate(np.full(3, 2.0), target)
    assert (constant_pred["srcc"], constant_pred["plcc"], constant_pred["krcc"]) == (0.0, 0.0, 0.0)
    assert constant_pred["r2"] == pytest.approx(r2_score(target, np.full(3, 2.0)))
    assert evaluate(np.full(3, 4.0), np.full(3, 4.0))["r2"] == 1.0
    assert evaluate(np.array([4.0, 5.0, 6.0]), np.full(3, 4.0))["r2"] == 0.0
    assert evaluate(np.array([4.0, 5.0, 6.0]), np.full(3, 4.0))["r2"] == r2_score(np.full(3, 4.0), [4.0, 5.0, 6.0])


@pytest.mark.parametrize(
    ("pred", "target", "message"),
    [
        ([1.0, float("nan"), 3.0], [1.0, 2.0, 3.0], "pred has 1 non-finite"),
        ([1.0, 2.0, 3.0], [1.0, float("inf"), 3.0], "target has 1 non-finite"),
        ([1.0, 2.0], [1.0, 2.0, 3.0], "differ in length: 2 vs 3"),
        ([1.0], [1.0], "at least 2"),
        (np.ones((2, 2)), np.ones((2, 2)), "shape"),
    ],
)
def test_bad_input_raises(pred, target, message):
    with pytest.raises(ValueError, match=message):
        evaluate(pred, target)


def test_accepts_column_vectors_and_tensors():
    torch = pytest.importorskip("torch")
    target = np.linspace(0, 1, 8)
    pred = torch.tensor(target[:, None] * 2)
    assert evaluate(pred, target)["srcc"] == pytest.approx(1.0)


def test_format_table():
    table = format_table({"spanet": evaluate([1.0, 2.0, 3.5], [1.0, 2.0, 3.0])}, ("r2", "srcc"))
    assert table.splitlines()[0] == "| | R2 | SRCC |"
    assert table.splitlines()[2].startswith("| spanet | 0.875 | 1.000 |")


def test_bootstrap_intervals_are_the_percentiles_of_resampled_metrics():
    from dqi.metrics import intervals

    rng = np.random.default_rng(1)
    target = rng.normal(60, 12, 80)
    pred = target + rng.normal(0, 8, 80)
    bounds = intervals(pred, target, names=("srcc", "r2", "plcc", "krcc"), resamples=300, seed=7)
    # the same resampling written out with scipy and scikit-learn
    picks = np.random.default_rng(7)
    draws = {"srcc": [], "r2": [], "plcc": [], "krcc": []}
    for _ in range(300):
        pick = picks.integers(0, 80, 80)
        a, b = pred[pick], target[pick]
        draws["srcc"].append(stats.spearmanr(a, b).statistic)
        draws["r2"].append(r2_score(b, a))
        draws["plcc"].append(stats.pearsonr(a, b).statistic)
        draws["krcc"].append(stats.kendalltau(a, b).statistic)
    for name, values in draws.items():
        assert bounds[name] == pytest.approx((np.percentile(values, 2.5), np.percentile(values, 97.5)), abs=1e-9)
    point = evaluate(pred, target)
    assert all(bounds[name][0] < point[name] < bounds[name][1] for name in bounds)
    assert intervals(pred, target, resamples=300, seed=7)["srcc"] == bounds["srcc"]  # seeded
    wide = intervals(pred[:20], target[:20], names=("srcc",), resamples=300, seed=7)["srcc"]
    assert wide[1] - wide[0] > bounds["srcc"][1] - bounds["srcc"][0]  # fewer frames, a wider interval
    assert all(np.isnan(intervals(pred, target, resamples=0)["srcc"]))
    with pytest.raises(ValueError, match="unknown metrics"):
        intervals(pred, target, names=("auc",))


def test_a_paired_difference_resamples_both_predictions_on_the_same_frames():
    from dqi.metrics import intervals, paired_difference

    rng = np.random.default_rng(2)
    target = rng.normal(60, 12, 120)
    shared = rng.normal(0, 4, 120)  # an error both predictors make: the paired interval cancels it
    better, worse = target + shared + rng.normal(0, 1, 120), target + shared + rng.normal(0, 8, 120)
    gap = paired_difference(better, worse, target, names=("srcc", "r2"), resamples=400, seed=3)
    # written out: both scored on each draw of frames, the percentiles of the differences
    picks, diffs = np.random.default_rng(3), []
    for _ in range(400):
        pick = picks.integers(0, 120, 120)
        diffs.append(stats.spearmanr(better[pick], target[pick]).statistic
                     - stats.spearmanr(worse[pick], target[pick]).statistic)
    assert gap["srcc"][1:] == pytest.approx((np.percentile(diffs, 2.5), np.percentile(diffs, 97.5)), abs=1e-9)
    assert gap["srcc"][0] == pytest.approx(evaluate(better, target)["srcc"] - evaluate(worse, target)["srcc"])
    assert 0 < gap["srcc"][1] < gap["srcc"][0] < gap["srcc"][2] and gap["r2"][1] > 0  # better, beyond the noise
    # two close predictors that share most of their error: the paired interval is far narrower than either's own
    close_a, close_b = target + 3 * shared + rng.normal(0, 1, 120), target + 3 * shared + rng.normal(0, 1, 120)
    paired = paired_difference(close_a, close_b, target, names=("srcc",), resamples=400, seed=3)["srcc"]
    apart = intervals(close_b, target, names=("srcc",), resamples=400, seed=3)["srcc"]
    assert paired[2] - paired[1] < 0.5 * (apart[1] - apart[0])
    same = paired_difference(worse, worse, target, names=("srcc",), resamples=50)["srcc"]
    assert same == (0.0, 0.0, 0.0)
    assert all(np.isnan(paired_difference(better, worse, target, resamples=0)["srcc"][1:]))
    with pytest.raises(ValueError, match="differ in length"):
        paired_difference(better, worse[:-1], target)
