"""dqi.experiments.scoring: results.csv, target_fit.csv and results.md of tables worked by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from dqi.experiments.layout import TEST_SETS, RunLayout
from dqi.experiments.predictors import Predictor
from dqi.experiments.scoring import FIT_COLUMNS, RESULT_COLUMNS, markdown, score, table2
from dqi.experiments.settings import Settings


def write_test_sets(out: Path) -> list[Predictor]:
    """Three label files of 8 frames and two predictors' prediction files, in the benchmark's layout."""
    rng = np.random.default_rng(0)
    layout = RunLayout(out)
    f1 = np.array([0.1, 0.3, 0.9, 0.8, 0.7, 0.95, 0.6, 0.2])  # failing: frames 0, 1, 7
    good = np.array([1.0, 2.0, 6.0, 5.0, 4.0, 8.0, 7.0, 3.0])  # ranks every failing frame below every other
    mixed = np.array([1.0, 6.0, 2.0, 5.0, 4.0, 8.0, 7.0, 3.0])  # frame 1 (failing) above 3 of the 5 passing
    (out / "data").mkdir(parents=True)
    ids = [f"{i:06d}" for i in range(8)]
    for test_set in TEST_SETS:
        pd.DataFrame({"frame_id": ids, "image_path": [f"/x/{i}.png" for i in ids], "dqi": good * 10, "f1": f1,
                      "recall": f1[::-1]}).to_parquet(layout.labels(test_set))
    predictors = [Predictor("good", "dqi"), Predictor("mixed", "f1")]
    for predictor, values in zip(predictors, (good, mixed)):
        for test_set in TEST_SETS:
            path = layout.predictions(predictor.name, test_set)
            path.parent.mkdir(parents=True, exist_ok=True)
            order = rng.permutation(8)  # scoring joins by frame id, not by row
            pd.DataFrame({"frame_id": np.array(ids)[order], "pred": values[order]}).to_csv(path, index=False)
    return predictors


def test_results_csv_of_a_table_worked_by_hand(tmp_path):
    predictors = write_test_sets(tmp_path)
    table, fit = score(Settings(out=str(tmp_path), resamples=50), predictors)
    written = pd.read_csv(tmp_path / "results.csv")
    assert list(written.columns[:len(RESULT_COLUMNS)]) == list(RESULT_COLUMNS)
    assert len(written) == 6 and set(written["test_set"]) == set(TEST_SETS)
    rows = written.set_index(["predictor", "test_set"])
    # 3 failing x 5 passing = 15 pairs; "mixed" scores failing frame 1 (6.0) above passing 5.0, 4.0 and 2.0,
    # and failing frame 7 (3.0) above passing 2.0: 11 of 15 pairs in order
    assert (rows["n"] == 8).all() and (rows["n_failing"] == 3).all()
    assert rows.loc[("good", "clean"), "auroc"] == pytest.approx(1.0)
    assert rows.loc[("mixed", "unseen"), "auroc"] == pytest.approx(11 / 15, abs=1e-4)
    assert rows.loc[("good", "clean"), "fpr_at_95tpr"] == 0.0
    assert rows.loc[("good", "clean"), "srcc_target"] == pytest.approx(1.0)  # against its own target, DQI
    assert rows.loc[("mixed", "clean"), "target"] == "f1"
    assert rows.loc[("mixed", "clean"), "auroc_lo"] <= 11 / 15 <= rows.loc[("mixed", "clean"), "auroc_hi"]
    assert "auroc_recall" in written.columns and len(table) == 6
    for test_set in TEST_SETS:  # one ROC figure per test set, for `dqi report`
        assert (tmp_path / "roc" / test_set / "roc_compare.png").is_file()
        assert json.loads((tmp_path / "roc" / test_set / "study.json").read_text())["study"] == "self-assessment"
    assert "| good | dqi | clean | 8 | 3 |" in markdown(table)
    assert list(fit.columns) == list(FIT_COLUMNS) and len(fit) == 6
    written_fit = pd.read_csv(tmp_path / "target_fit.csv")
    assert list(written_fit.columns) == list(FIT_COLUMNS)
    np.testing.assert_allclose(written_fit["srcc"], fit["srcc"], atol=1e-4)  # the file is the table returned
    fit = fit.set_index(["predictor", "test_set"])
    assert fit.loc[("good", "clean"), "srcc"] == pytest.approx(1.0)  # "good" is DQI / 10: perfectly ranked,
    assert fit.loc[("good", "clean"), "r2"] < 0  # ... on the wrong scale
    mixed = fit.loc[("mixed", "degraded")]
    truth = pd.read_parquet(RunLayout(tmp_path).labels("degraded")).set_index("frame_id")["f1"]
    preds = pd.read_csv(RunLayout(tmp_path).predictions("mixed", "degraded"), dtype={"frame_id": str})
    assert mixed["srcc"] == pytest.approx(stats.spearmanr(preds["pred"], truth.loc[preds["frame_id"]]).statistic)
    assert mixed["srcc_lo"] <= mixed["srcc"] <= mixed["srcc_hi"]


def test_every_predictor_is_compared_with_the_confidence_baseline_on_the_same_frames(tmp_path):
    predictors = write_test_sets(tmp_path)
    layout = RunLayout(tmp_path)
    baseline = Predictor("confidence", "f1")
    mixed = pd.read_csv(layout.predictions("mixed", "clean"), dtype={"frame_id": str})
    for test_set in TEST_SETS:  # the baseline predicts what "mixed" predicts: no gain for it
        path = layout.predictions(baseline.name, test_set)
        path.parent.mkdir(parents=True, exist_ok=True)
        mixed.iloc[::-1].to_csv(path, index=False)
    table, _ = score(Settings(out=str(tmp_path), resamples=50), [*predictors, baseline])
    rows = table.set_index(["predictor", "test_set"])
    for test_set in TEST_SETS:
        assert rows.loc[("good", test_set), "auroc_gain"] == pytest.approx(1 - 11 / 15, abs=1e-9)
        assert rows.loc[("mixed", test_set), ["auroc_gain", "auroc_gain_lo", "auroc_gain_hi"]].tolist() == [0, 0, 0]
        assert np.isnan(rows.loc[("confidence", test_set), "auroc_gain"])
    assert "| +0.267 [" in markdown(table)


def test_table2_is_the_target_fit_view_of_its_rows(tmp_path):
    layout = RunLayout(tmp_path)
    fit = pd.DataFrame([{"predictor": name, "target": "dqi", "test_set": test_set, "n": 8, "r2": 0.5, "r2_lo": 0.4,
                         "r2_hi": 0.6, "srcc": srcc, "srcc_lo": srcc - 0.1, "srcc_hi": srcc + 0.1, "plcc": 0.7,
                         "plcc_lo": 0.6, "plcc_hi": 0.8}
                        for name, srcc in (("tres", 0.77), ("spanet_small", 0.83), ("saliency", 0.5))
                        for test_set in TEST_SETS])
    fit.to_csv(layout.target_fit, index=False)
    layout.eval("tres", "clean").parent.mkdir(parents=True)
    layout.eval("tres", "clean").write_text(json.dumps({"parameters": 30_500_000}))
    (layout.run("tres") / "summary.json").write_text(json.dumps({"best_epoch": 17}))
    lines = table2(layout).splitlines()
    assert len(lines) == 4  # the Table 2 rows only, in the paper's order: SPA-NET first
    assert lines[2] == "| SPA-NET (small) |  |  | 0.500 [0.400, 0.600] | 0.830 [0.730, 0.930] | 0.700 [0.600, 0.800] |"
    assert lines[3].startswith("| TReS | 30.50 | 17 | 0.500 [0.400, 0.600] | 0.770 [0.670, 0.870] |")
