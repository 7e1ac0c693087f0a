"""dqi operating-points: the condition parser, ROC against sklearn, the suggested threshold, the CLI."""

from __future__ import annotations

import csv
import doctest
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import roc_auc_score, roc_curve

import dqi.monitor.operating_points
from dqi.cli import main
from dqi.errors import ConfigError, DataError
from dqi.monitor.operating_points import Condition, auroc, parse_condition, roc_table, suggest_threshold


def test_docstring_examples_run():
    assert doctest.testmod(dqi.monitor.operating_points).failed == 0


@pytest.mark.parametrize("text, expected", [
    ("f1<0.5", Condition("f1", "<", 0.5)),
    (" recall <= 1e-1 ", Condition("recall", "<=", 0.1)),
    ("attr_fog>=.5", Condition("attr_fog", ">=", 0.5)),
    ("n_gt==0", Condition("n_gt", "==", 0.0)),
    ("ap50!=-2", Condition("ap50", "!=", -2.0)),
])
def test_parse_condition(text, expected):
    assert parse_condition(text) == expected


@pytest.mark.parametrize("text", ["f1", "f1 < ", "<0.5", "f1 < 0.5 or 1", "__import__('os').system('x')<1",
                                  "f1 <> 0.5", "f1 < nan", "f1 < inf", "1f < 0.5", "f1 =< 0.5"])
def test_parse_condition_rejects_everything_else(text):
    with pytest.raises(ConfigError, match="column"):
        parse_condition(text)


def _scores(seed: int, n: int = 300, ties: bool = False):
    rng = np.random.default_rng(seed)
    bad = rng.random(n) < 0.3
    pred = rng.normal(50, 10, n) - 8 * bad  # bad frames score lower, with overlap
    return (np.round(pred / 5) * 5 if ties else pred), bad


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_roc_and_auroc_match_sklearn(seed, ties):
    pred, bad = _scores(seed, ties=ties)
    table = roc_table(pred, bad)
    assert auroc(table) == pytest.approx(roc_auc_score(bad, -pred), abs=1e-12)
    fpr, tpr, _ = roc_curve(bad, -pred, drop_intermediate=False)
    ours = set(zip(np.round(table["false_alarm_rate"], 12), np.round(table["detection_rate"], 12)))
    assert ours == set(zip(np.round(fpr, 12), np.round(tpr, 12)))
    # Each row's counts, recomputed by a plain loop over the frames.
    for row in table.itertuples():
        alarm = pred < row.threshold
        assert (row.tp, row.fp) == (int((alarm & bad).sum()), int((alarm & ~bad).sum()))
        assert row.missed_frame_rate == pytest.approx(1 - row.tp / bad.sum())


@pytest.mark.parametrize("target", [0.0, 0.05, 0.2, 1.0])
def test_suggested_threshold_is_the_most_sensitive_within_the_budget(target):
    pred, bad = _scores(3)
    row = suggest_threshold(roc_table(pred, bad), target)
    far = lambda t: float(((pred < t) & ~bad).sum() / (~bad).sum())  # noqa: E731
    assert far(row["threshold"]) <= target
    # No threshold between it and the next distinct prediction above gives more alarms within the budget.
    above = np.sort(np.unique(pred[pred >= row["threshold"]]))
    if len(above):
        assert far(above[0] + 1e-9) > target


def test_roc_needs_both_classes():
    with pytest.raises(DataError, match="bad and good"):
        roc_table(np.arange(5.0), np.zeros(5, bool))


def _write_inputs(root: Path, n: int = 60, seed: int = 0) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    """A label file in `dqi label`'s columns and predictions in `dqi predict`'s format, images on disk."""
    rng = np.random.default_rng(seed)
    images = root / "image_2"
    images.mkdir(parents=True)
    f1 = rng.uniform(0, 1, n)
    pred = 40 + 30 * f1 + rng.normal(0, 6, n)
    rows = []
    for i in range(n):
        path = images / f"{i:06d}.png"
        cv2.imwrite(str(path), np.zeros((4, 4, 3), np.uint8))
        rows.append({"frame_id": f"{i:06d}", "image_path": str(path), "relative_path": path.name, "dqi": pred[i] + 1,
                     "f1": f1[i], "recall": f1[i], "dqi_version": "1"})
    labels = root / "labels.parquet"
    pd.DataFrame(rows).to_parquet(labels)
    preds = root / "preds.csv"
    order = rng.permutation(n)  # the join must not rely on row order
    with open(preds, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["source", "frame", "timestamp", "dqi"])
        for i in order:
            writer.writerow([rows[i]["image_path"], 0, "", f"{pred[i]:.6f}"])
    return labels, preds, f1, np.round(pred, 6)


def test_cli_end_to_end(tmp_path, capsys):
    labels, preds, f1, pred = _write_inputs(tmp_path)
    out = tmp_path / "op"
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(preds), "--bad", "f1<0.4",
                 "--out", str(out), "--target-far", "0.1"]) == 0
    summary = json.loads((out / "operating_point.json").read_text())
    bad = f1 < 0.4
    assert summary["auroc"] == pytest.approx(roc_auc_score(bad, -pred), abs=1e-9)
    assert (summary["n_bad"], summary["n_good"], summary["join"]) == (int(bad.sum()), int((~bad).sum()), "image_path")
    threshold = summary["threshold"]
    assert ((pred < threshold) & ~bad).sum() / (~bad).sum() == pytest.approx(summary["false_alarm_rate"])
    assert summary["false_alarm_rate"] <= 0.1 and summary["dqi_definition_version"] == "1"
    table = pd.read_csv(out / "operating_points.csv")
    assert list(table.columns) == ["threshold", "alarms", "tp", "fp", "fn", "tn", "false_alarm_rate",
                                   "detection_rate", "missed_frame_rate"]
    assert len(table) == len(np.unique(pred)) + 1
    image = cv2.imread(str(out / "roc.png"))
    assert image is not None and image.shape[0] > 200 and image.std() > 10
    assert "AUROC" in capsys.readouterr().out


def test_cli_joins_by_stem_when_the_dataset_moved_and_by_frame_id(tmp_path):
    labels, preds, f1, pred = _write_inputs(tmp_path)
    moved = pd.read_csv(preds)
    moved["source"] = moved["source"].str.replace(str(tmp_path), "/elsewhere", regex=False)
    moved.to_csv(tmp_path / "moved.csv", index=False)
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(tmp_path / "moved.csv"),
                 "--bad", "f1<0.4", "--out", str(tmp_path / "a")]) == 0
    a = json.loads((tmp_path / "a" / "operating_point.json").read_text())
    assert a["join"] == "file name stem = frame_id" and a["n_joined"] == 60
    by_id = moved.assign(frame_id=moved["source"].map(lambda p: Path(p).stem)).drop(columns="source")
    by_id.to_csv(tmp_path / "ids.csv", index=False)
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(tmp_path / "ids.csv"),
                 "--bad", "f1<0.4", "--out", str(tmp_path / "b")]) == 0
    b = json.loads((tmp_path / "b" / "operating_point.json").read_text())
    assert b["join"] == "frame_id" and b["auroc"] == pytest.approx(a["auroc"])


def test_cli_bad_input_is_one_clear_message(tmp_path, capsys):
    labels, preds, _, _ = _write_inputs(tmp_path)
    out = str(tmp_path / "op")
    cases = [
        (["--bad", "f2<0.5"], "f2"),  # unknown column, with a suggestion
        (["--bad", "f1<0.5; import os"], "<column><op><number>"),
        (["--bad", "f1<-1"], "no frame of 60 is bad"),
        (["--bad", "f1<0.5", "--target-far", "2"], "target-far"),
    ]
    for extra, message in cases:
        assert main(["operating-points", "--labels", str(labels), "--predictions", str(preds),
                     "--out", out, *extra]) == 2
        assert message in capsys.readouterr().err
    lines = preds.read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0] + ",nan"
    broken = tmp_path / "broken.csv"
    broken.write_text("\n".join(lines) + "\n")
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(broken), "--bad", "f1<0.5",
                 "--out", out]) == 2
    assert f"{broken}:4" in capsys.readouterr().err
    assert main(["operating-points", "--labels", str(tmp_path / "none.parquet"), "--predictions", str(preds),
                 "--bad", "f1<0.5", "--out", out]) == 2
    assert "label file not found" in capsys.readouterr().err


def test_several_predictors_are_compared_on_the_frames_they_share(tmp_path, capsys):
    labels, preds, f1, pred = _write_inputs(tmp_path)
    rng = np.random.default_rng(5)
    table = pd.read_parquet(labels)
    other = tmp_path / "eval_preds.csv"  # `dqi eval --predictions` format, frame_id + pred, 10 frames fewer
    noisy = f1 + rng.normal(0, 0.5, len(f1))
    pd.DataFrame({"frame_id": table["frame_id"][10:], "f1": f1[10:], "pred": noisy[10:]}).to_csv(other, index=False)
    out = tmp_path / "op"
    assert main(["operating-points", "--labels", str(labels), "--predictions", f"clean={preds}", "--bad", "f1<0.4",
                 "--out", str(out), "--predictions", f"noisy={other}", "--resamples", "200"]) == 0
    comparison = pd.read_csv(out / "comparison.csv").set_index("name")
    assert list(comparison.index) == ["clean", "noisy"] and (comparison["n"] == 50).all()
    bad = f1[10:] < 0.4
    assert comparison.loc["clean", "auroc"] == pytest.approx(roc_auc_score(bad, -pred[10:]), abs=1e-6)
    assert comparison.loc["noisy", "auroc"] == pytest.approx(roc_auc_score(bad, -noisy[10:]), abs=1e-6)
    assert comparison.loc["clean", "auroc"] > comparison.loc["noisy", "auroc"]  # less noise, better flags
    for name in comparison.index:  # a 95 % bootstrap interval around each estimate
        assert comparison.loc[name, "auroc_lo"] <= comparison.loc[name, "auroc"] <= comparison.loc[name, "auroc_hi"]
    assert comparison.loc["noisy", "auroc_hi"] - comparison.loc["noisy", "auroc_lo"] > 0.02
    assert "clean AUROC" in capsys.readouterr().out
    figure = cv2.imread(str(out / "roc_compare.png"))
    assert figure is not None and figure.std() > 10
    # the first file sets the monitor's threshold, scored on every frame it has
    assert json.loads((out / "operating_point.json").read_text())["n_joined"] == 60
    study = json.loads((out / "study.json").read_text())
    assert study["study"] == "operating-points" and study["settings"]["predictions"]["noisy"] == str(other)

    from dqi.report.html import write_report  # `dqi report` shows the comparison table and the ROC figure

    page = write_report([out], tmp_path / "report.html").read_text()
    assert "comparison.csv" in page and "roc_compare.png" in page and page.count("data:image/png;base64") >= 2
    assert f"{comparison.loc['noisy', 'auroc']:.4g}" in page


def test_predictions_are_named_by_their_stem_or_name(tmp_path):
    from dqi.monitor.operating_points import named_predictions

    odd = tmp_path / "a=b.csv"  # an existing file is a file, even with "=" in its name
    odd.write_text("frame_id,pred\n")
    assert named_predictions(["x/preds.csv", "spanet=s.csv", str(odd)]) == {
        "preds": "x/preds.csv", "spanet": "s.csv", "a=b": str(odd)}
    for specs in (["a.csv", "a.csv"], ["s=a.csv", "s=b.csv"], ["bad name=a.csv"], ["s="]):
        with pytest.raises(ConfigError):
            named_predictions(specs)


def test_one_file_named_twice_compares_with_itself(tmp_path, capsys):
    labels, preds, f1, _ = _write_inputs(tmp_path)
    out = tmp_path / "op"
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(preds), "--bad", "f1<0.4",
                 "--out", str(out), "--predictions", f"again={preds}", "--resamples", "0"]) == 0
    comparison = pd.read_csv(out / "comparison.csv").set_index("name")
    assert list(comparison.index) == ["preds", "again"] and comparison["auroc_lo"].isna().all()
    assert comparison.loc["preds", "auroc"] == comparison.loc["again", "auroc"]
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(preds), "--bad", "f1<0.4",
                 "--out", str(tmp_path / "x"), "--predictions", "no equals sign=x"]) == 2
    assert "NAME=FILE" in capsys.readouterr().err


def test_scores_of_an_f1_model_are_called_predicted_f1(tmp_path, capsys, monkeypatch):
    from dqi.monitor.operating_points import score_target
    from dqi.report import plots

    labels, preds, f1, pred = _write_inputs(tmp_path)
    table = pd.read_csv(preds).rename(columns={"dqi": "f1"})  # `dqi predict` names the column by the target
    table["f1"] = (table["f1"] - 40) / 30
    table.to_csv(tmp_path / "f1.csv", index=False)
    figures = []
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda figure, path: figures.append(figure) or save(figure, path))
    assert main(["operating-points", "--labels", str(labels), "--predictions", str(tmp_path / "f1.csv"),
                 "--bad", "f1<0.4", "--out", str(tmp_path / "op")]) == 0
    assert json.loads((tmp_path / "op" / "operating_point.json").read_text())["target"] == "f1"
    assert figures[0].axes[1].get_xlabel() == "threshold (alarm when predicted F1 < t)"
    assert "of predicted F1" in capsys.readouterr().out
    assert score_target(pd.DataFrame(columns=["frame_id", "f1", "pred"])) == "f1"  # `dqi eval --predictions`
    assert score_target(pd.read_csv(preds)) == "dqi"


def test_a_threshold_that_catches_nothing_or_alarms_more_than_it_must_is_warned_of():
    """Issue 38, item 7: the warnings `dqi operating-points` prints and writes under "warnings"."""
    from dqi.monitor.operating_points import threshold_warnings

    bad = np.array([True] + [False] * 10)
    # the bad frame scores highest: no threshold within 10 % false alarms catches it
    table = roc_table(np.array([20.0, *range(2, 12)]), bad)
    (warning,) = threshold_warnings(table, suggest_threshold(table, 0.1))
    assert "catches none of the 1 bad frames" in warning
    # the bad frame scores lowest: the largest threshold within 10 % also alarms on a good frame, which a lower one
    # (between the bad frame's score and the good ones') does not
    table = roc_table(np.array([1.0, *range(2, 12)]), bad)
    suggested = suggest_threshold(table, 0.1)
    assert (suggested["tp"], suggested["fp"]) == (1, 1)
    (warning,) = threshold_warnings(table, suggested)
    assert "more than it must" in warning and "the same 1 bad frames with 0" in warning
    assert threshold_warnings(table, suggest_threshold(table, 0.0)) == []


def test_frames_the_model_was_trained_on_are_left_out_unless_kept(tmp_path, capsys):
    """Issue 38, item 7: the train frames of the model's run (`--run DIR`, or the run the predictions' journal
    names), the images of its label file, are left out of the ROC; --include-training-frames keeps them;
    predictions of training frames only are refused."""
    from dqi.training.data import write_split

    labels, preds, f1, pred = _write_inputs(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    ids = [f"{i:06d}" for i in range(60)]
    write_split(run / "split.csv", ids[:20], ids[20:40], ids[40:])
    base = ["operating-points", "--labels", str(labels), "--predictions", str(preds), "--bad", "f1<0.4"]
    capsys.readouterr()
    # a run of another dataset whose frames have the same ids: none of these frames trained it
    other, _, _, _ = _write_inputs(tmp_path / "other")
    (run / "config.yaml").write_text(f"labels: {other}\n")
    assert main([*base, "--run", str(run), "--out", str(tmp_path / "o")]) == 0
    assert json.loads((tmp_path / "o" / "operating_point.json").read_text())["n_joined"] == 60
    (run / "config.yaml").write_text(f"labels: {labels}\n")
    assert main([*base, "--run", str(run), "--out", str(tmp_path / "a")]) == 0
    summary = json.loads((tmp_path / "a" / "operating_point.json").read_text())
    assert summary["n_joined"] == 40 and summary["n_training_frames"] == 0
    assert summary["auroc"] == pytest.approx(roc_auc_score(f1[20:] < 0.4, -pred[20:]), abs=1e-9)
    assert "20 of 60 frames are of the model's training split" in capsys.readouterr().err
    # the same run found through the journal `dqi predict` left beside its CSV
    journal = preds.with_name(preds.name + ".journal.jsonl")
    journal.write_text(json.dumps({"dqi_predict_journal": 1, "model": str(run / "best.pt")}) + "\n")
    assert main([*base, "--out", str(tmp_path / "b")]) == 0
    assert json.loads((tmp_path / "b" / "operating_point.json").read_text())["n_joined"] == 40
    assert main([*base, "--include-training-frames", "--out", str(tmp_path / "c")]) == 0
    summary = json.loads((tmp_path / "c" / "operating_point.json").read_text())
    assert summary["n_joined"] == 60 and summary["n_training_frames"] == 20
    assert "kept (--include-training-frames): their rates are optimistic" in capsys.readouterr().err
    write_split(run / "split.csv", ids, [], [])
    assert main([*base, "--out", str(tmp_path / "d")]) == 2
    assert "all 60 frames of the predictions trained the model" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
