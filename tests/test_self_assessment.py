"""benchmarks/self_assessment.py in pieces: its stages' resume logic, its predictor table and its scoring.

The benchmark itself (minutes even with --quick) is never run here; these are the parts that decide
what it skips, what it trains and what it writes, on tiny files the tests write.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from tests.helpers import load_benchmark


@pytest.fixture(scope="module")
def bench():
    module = load_benchmark("self_assessment")
    yield module
    sys.modules.pop("self_assessment", None)


def test_a_stage_with_its_output_is_skipped_and_one_without_is_an_error(bench, tmp_path, capsys):
    stages = bench.Stages(tmp_path)
    marker = tmp_path / "done.txt"
    calls = []
    for _ in range(2):  # the second run finds the marker: a killed run picks up after it
        stages.run("make", marker.is_file, lambda: (calls.append(1), marker.write_text("x")))
    assert len(calls) == 1 and [name for name, _ in stages.timings] == ["make"]
    assert "make: done before, skipped" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="did not finish"):
        stages.run("broken", lambda: False, lambda: None)


def test_predictors_of_other_branches_are_skipped_until_they_exist(bench):
    table = {p.name: p for p in bench.PREDICTORS}
    assert bench.unavailable(table["spanet_small"]) is None and bench.unavailable(table["oracle_dqi"]) is None
    assert bench.unavailable(table["online_dqi"]) is None
    table2 = ("vit_small", "hyperiqa", "dbcnn", "tres", "spanet_small_no_pe")  # Table 2's rows, an ablation
    assert all(bench.unavailable(table[n]) is None and table[n].target == "dqi" for n in table2)
    assert "not in this checkout" in bench.unavailable(bench.Predictor("x", "dqi", {"model": "no-such-model"}))
    assert "TrainConfig has no" in bench.unavailable(bench.Predictor("x", "f1", {"model": "spanet", "wings": 2}))
    settings = bench.Settings(out="o", iqa="dbcnn", predictors="iqa_f1,saliency")
    # in the order given: the order they run
    assert [(p.name, p.train["model"]) for p in bench.chosen(settings)] == [("iqa_f1", "dbcnn"),
                                                                            ("saliency", "saliency")]
    with pytest.raises(SystemExit, match="unknown --predictors"):
        bench.chosen(bench.Settings(out="o", predictors="spanet_tiny"))


def test_train_configs_share_the_frames_and_the_recipe(bench, tmp_path):
    settings = bench.Settings(out=str(tmp_path), epochs=3, paper_epochs=7, image_size=96)
    table = {p.name: p for p in bench.PREDICTORS}
    small, paper = (bench.train_config(settings, table[n]) for n in ("spanet_small_f1", "spanet_paper"))
    online = bench.train_config(settings, table["online_dqi"])
    assert small.labels == paper.labels == online.labels == str(tmp_path / "data" / "train.labels.parquet")
    assert (small.target, small.epochs, small.image_size, paper.epochs, small.test_fraction) == ("f1", 3, 96, 7, 0.0)
    assert online.detections == str(tmp_path / "data" / "train.detections.json") and online.image_size is None
    assert small.detections is None
    # `--paper-epochs` is for both presets of the paper's size, not for `small`
    plus = bench.train_config(settings, table["spanet_paper_plus"])
    assert (plus.preset, plus.epochs, plus.labels) == ("paper+", 7, small.labels)
    # a seed-sweep row is its base row at another training seed: the same frames, split and recipe
    base, swept = (bench.train_config(settings, table[n]) for n in ("spanet_small_sp300", "spanet_small_sp300_seed2"))
    assert (base.seed, swept.seed, swept.out) == (0, 2, str(tmp_path / "runs" / "spanet_small_sp300_seed2"))
    assert dataclasses.replace(swept, seed=base.seed, out=base.out) == base


def test_a_finished_run_is_skipped_only_with_the_same_settings(bench, tmp_path):
    settings = bench.Settings(out=str(tmp_path), epochs=3)
    table = {p.name: p for p in bench.PREDICTORS}
    config = bench.train_config(settings, table["spanet_small"])
    run = Path(config.out)
    assert not bench._trained(config)
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {**config.to_dict(), "workers": 9}}))
    (run / "summary.json").write_text("{}")
    assert bench._trained(config)  # loader workers do not change a result
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {**config.to_dict(), "epochs": 20}}))
    with pytest.raises(SystemExit, match="epochs"):
        bench._trained(config)
    closed = bench.train_config(settings, table["saliency"])
    folder = Path(closed.out)
    folder.mkdir(parents=True)
    (folder / "linear.json").write_text("{}")
    (folder / "summary.json").write_text(json.dumps({"train_config": closed.to_dict()}))
    assert bench._trained(closed)
    (folder / "summary.json").write_text(json.dumps({"train_config": {**closed.to_dict(), "target": "f1"}}))
    assert not bench._trained(closed)  # fitted again: seconds, deterministic


def _write_test_sets(bench, out: Path):
    """Three label files of 8 frames and two predictors' prediction files, in the benchmark's layout."""
    rng = np.random.default_rng(0)
    f1 = np.array([0.1, 0.3, 0.9, 0.8, 0.7, 0.95, 0.6, 0.2])  # failing: frames 0, 1, 7
    good = np.array([1.0, 2.0, 6.0, 5.0, 4.0, 8.0, 7.0, 3.0])  # ranks every failing frame below every other
    mixed = np.array([1.0, 6.0, 2.0, 5.0, 4.0, 8.0, 7.0, 3.0])  # frame 1 (failing) above 3 of the 5 passing
    (out / "data").mkdir(parents=True)
    ids = [f"{i:06d}" for i in range(8)]
    for test_set in bench.TEST_SETS:
        pd.DataFrame({"frame_id": ids, "image_path": [f"/x/{i}.png" for i in ids], "dqi": good * 10, "f1": f1,
                      "recall": f1[::-1]}).to_parquet(bench.label_path(out, test_set))
    predictors = [bench.Predictor("good", "dqi"), bench.Predictor("mixed", "f1")]
    for predictor, score in zip(predictors, (good, mixed)):
        for test_set in bench.TEST_SETS:
            path = bench.prediction_path(out, predictor, test_set)
            path.parent.mkdir(parents=True, exist_ok=True)
            order = rng.permutation(8)  # scoring joins by frame id, not by row
            pd.DataFrame({"frame_id": np.array(ids)[order], "pred": score[order]}).to_csv(path, index=False)
    return predictors


def test_results_csv_of_a_table_worked_by_hand(bench, tmp_path):
    predictors = _write_test_sets(bench, tmp_path)
    table, fit = bench.score(bench.Settings(out=str(tmp_path), resamples=50), predictors)
    written = pd.read_csv(tmp_path / "results.csv")
    assert list(written.columns[:len(bench.RESULT_COLUMNS)]) == list(bench.RESULT_COLUMNS)
    assert len(written) == 6 and set(written["test_set"]) == set(bench.TEST_SETS)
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
    for test_set in bench.TEST_SETS:  # one ROC figure per test set, for `dqi report`
        assert (tmp_path / "roc" / test_set / "roc_compare.png").is_file()
        assert json.loads((tmp_path / "roc" / test_set / "study.json").read_text())["study"] == "self-assessment"
    assert "| good | dqi | clean | 8 | 3 |" in bench.markdown(table)
    assert list(fit.columns) == list(bench.FIT_COLUMNS) and len(fit) == 6
    written_fit = pd.read_csv(tmp_path / "target_fit.csv")
    assert list(written_fit.columns) == list(bench.FIT_COLUMNS)
    np.testing.assert_allclose(written_fit["srcc"], fit["srcc"], atol=1e-4)  # the file is the table returned
    fit = fit.set_index(["predictor", "test_set"])
    assert fit.loc[("good", "clean"), "srcc"] == pytest.approx(1.0)  # "good" is DQI / 10: perfectly ranked,
    assert fit.loc[("good", "clean"), "r2"] < 0  # ... on the wrong scale
    mixed = fit.loc[("mixed", "degraded")]
    truth = pd.read_parquet(bench.label_path(tmp_path, "degraded")).set_index("frame_id")["f1"]
    preds = pd.read_csv(bench.prediction_path(tmp_path, predictors[1], "degraded"), dtype={"frame_id": str})
    assert mixed["srcc"] == pytest.approx(stats.spearmanr(preds["pred"], truth.loc[preds["frame_id"]]).statistic)
    assert mixed["srcc_lo"] <= mixed["srcc"] <= mixed["srcc_hi"]


def test_the_world_names_the_default_detector_by_its_weights(bench, tmp_path):
    """Two checkpoints are two worlds; `default` and `default:FILE` of the same file are one."""
    from dqi._util.journal import check_manifest
    from dqi.detectors.default_model import DefaultDetectorConfig, build_model, save_checkpoint
    from dqi.detectors.training import file_sha256
    from dqi.errors import ConfigError

    for name, convs in (("a.pt", 1), ("b.pt", 2)):
        config = DefaultDetectorConfig(classes=("car",), width=96, height=32, head_convs=convs)
        save_checkpoint(tmp_path / name, build_model(config), config)
    a, b = (bench.Settings(out=str(tmp_path), detector=f"default:{tmp_path / n}").world() for n in ("a.pt", "b.pt"))
    assert a["detector"] == b["detector"] == "default"
    assert a["detector_sha256"] == file_sha256(tmp_path / "a.pt") != b["detector_sha256"]
    other = bench.Settings(out=str(tmp_path), detector="torchvision:fcos_resnet50_fpn").world()
    assert (other["detector"], other["detector_sha256"]) == ("torchvision:fcos_resnet50_fpn", "")
    check_manifest(tmp_path / "self_assessment.json", a)
    with pytest.raises(ConfigError, match="detector_sha256"):
        check_manifest(tmp_path / "self_assessment.json", b)


def test_the_preset_boxes_cut_from_the_raw_output_are_those_detected_at_the_preset(bench, tmp_path):
    """The benchmark detects once down to RAW_SCORE and keeps score >= 0.4 for the labels: on the default
    detector that must give the boxes that detecting at the yolov4 preset gives (NMS commutes with the cut)."""
    from dqi.datasets import open_dataset, read_detections
    from dqi.detectors.command import detect_dataset
    from dqi.synth import generate

    world = tmp_path / "world"
    generate(world, 6, 7, size=(621, 188), workers=1, progress=False)
    spec = f"kitti:{world}"
    detect_dataset(spec, tmp_path / "preset.json", preset="yolov4", batch_size=3, device="cpu")
    bench._detect(bench.Settings(out=str(tmp_path)), world, tmp_path / "raw.json")
    bench._threshold(world, tmp_path / "raw.json", tmp_path / "cut.json")
    dataset = open_dataset(spec)
    direct, raw, cut = (read_detections(tmp_path / f"{n}.json", dataset) for n in ("preset", "raw", "cut"))
    assert sum(map(len, direct.values())) > 10
    assert sum(map(len, raw.values())) > sum(map(len, direct.values()))  # the raw file keeps the low scores
    for frame in dataset.frames:
        a, b = direct.get(frame.frame_id), cut.get(frame.frame_id)
        if a is None or b is None:
            assert len(a or b or ()) == 0, frame.frame_id
            continue
        order_a, order_b = np.argsort(-a.scores, kind="stable"), np.argsort(-b.scores, kind="stable")
        np.testing.assert_allclose(a.scores[order_a], b.scores[order_b], atol=1e-6)
        np.testing.assert_allclose(a.xyxy[order_a], b.xyxy[order_b], atol=1e-3)
        assert [a.labels[i] for i in order_a] == [b.labels[i] for i in order_b]
        assert b.scores.min(initial=1.0) >= 0.4


def test_raw_predictors_read_the_raw_output_and_the_others_the_preset_boxes(bench, tmp_path):
    settings = bench.Settings(out=str(tmp_path))
    table = {p.name: p for p in bench.PREDICTORS}
    data = tmp_path / "data"
    assert bench.train_config(settings, table["detection_summary_raw_f1"]).detections == \
        str(data / "train.raw.detections.json")
    assert bench.train_config(settings, table["detection_summary_f1"]).detections == str(data / "train.detections.json")
    assert bench.predictor_detections(tmp_path, table["image_detections_raw_f1"], "unseen") == \
        data / "unseen.raw.detections.json"
    assert bench.predictor_detections(tmp_path, table["confidence"], "unseen") == data / "unseen.detections.json"


def test_timings_of_earlier_invocations_are_kept(bench, tmp_path):
    path = tmp_path / "timings.csv"
    pd.DataFrame({"stage": ["detect train", "train a", "total this session"], "seconds": [400.0, 9.0, 409.0]}) \
        .to_csv(path, index=False)
    merged = bench.merged_timings(path, [("train a", 12.0), ("train b", 30.0)], 45.0)
    assert merged.values.tolist() == [["detect train", 400.0], ["train a", 12.0], ["train b", 30.0],
                                      ["total this session", 45.0]]
    assert bench.merged_timings(tmp_path / "none.csv", [], 1.0).values.tolist() == [["total this session", 1.0]]


def test_every_predictor_is_compared_with_the_confidence_baseline_on_the_same_frames(bench, tmp_path):
    predictors = _write_test_sets(bench, tmp_path)
    baseline = bench.Predictor("confidence", "f1")
    mixed = pd.read_csv(bench.prediction_path(tmp_path, predictors[1], "clean"), dtype={"frame_id": str})
    for test_set in bench.TEST_SETS:  # the baseline predicts what "mixed" predicts: no gain for it
        path = bench.prediction_path(tmp_path, baseline, test_set)
        path.parent.mkdir(parents=True, exist_ok=True)
        mixed.iloc[::-1].to_csv(path, index=False)
    table, _ = bench.score(bench.Settings(out=str(tmp_path), resamples=50), [*predictors, baseline])
    rows = table.set_index(["predictor", "test_set"])
    for test_set in bench.TEST_SETS:
        assert rows.loc[("good", test_set), "auroc_gain"] == pytest.approx(1 - 11 / 15, abs=1e-9)
        assert rows.loc[("mixed", test_set), ["auroc_gain", "auroc_gain_lo", "auroc_gain_hi"]].tolist() == [0, 0, 0]
        assert np.isnan(rows.loc[("confidence", test_set), "auroc_gain"])
    assert "| +0.267 [" in bench.markdown(table)


def test_keep_copies_what_paired_fit_reads_and_no_model(bench, tmp_path):
    run, dest, rng = tmp_path / "run", tmp_path / "kept", np.random.default_rng(3)
    (run / "data").mkdir(parents=True)
    (run / "self_assessment.json").write_text("{}\n")
    (run / "results.csv").write_text("predictor\nclose\n")
    ids = [f"{i:06d}" for i in range(40)]
    for test_set in ("train", *bench.TEST_SETS):
        dqi = rng.normal(60, 12, 40)
        pd.DataFrame({"frame_id": ids, "image_path": [f"/x/{i}.png" for i in ids], "dqi": dqi}).to_parquet(
            bench.label_path(run, test_set))
        if test_set == "train":
            continue
        for name, noise in (("close", 2.0), ("far", 10.0)):
            folder = run / "runs" / name
            folder.mkdir(parents=True, exist_ok=True)
            pd.DataFrame({"frame_id": ids, "dqi": dqi, "pred": dqi + rng.normal(0, noise, 40)}).to_csv(
                folder / f"pred_{test_set}.csv", index=False)
            (folder / f"eval_{test_set}.json").write_text("{}\n")
    for name in ("close", "far"):
        (run / "runs" / name / "best.pt").write_bytes(b"model")
    (run / "runs" / "untested").mkdir()
    (run / "runs" / "untested" / "summary.json").write_text("{}\n")
    written = bench.keep(run, dest)
    kept = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert kept == sorted(str(p.relative_to(dest)) for p in written)
    assert "self_assessment.json" in kept and "results.csv" in kept
    assert {f"data/{s}.labels.parquet" for s in bench.TEST_SETS} <= set(kept)
    assert "data/train.labels.parquet" not in kept and not any(k.endswith(".pt") for k in kept)
    assert not (dest / "runs" / "untested").exists()  # no test predictions: nothing to pair
    paired = load_benchmark("paired_fit")
    try:
        before = paired.compare(run, [("close", "far", "x")], resamples=100)
        after = paired.compare(dest, [("close", "far", "x")], resamples=100)
    finally:
        sys.modules.pop("paired_fit", None)
    pd.testing.assert_frame_equal(before, after)
    with pytest.raises(SystemExit, match="inside the run"):
        bench.keep(run, run / "copy")
    with pytest.raises(SystemExit, match="not a self-assessment folder"):
        bench.keep(tmp_path / "absent", tmp_path / "elsewhere")


def test_keep_into_a_kept_run_of_the_same_world_adds_the_predictors_and_scores_them_all(bench, tmp_path):
    first, later, dest = tmp_path / "first", tmp_path / "later", tmp_path / "kept"
    settings = bench.Settings(out=str(first), resamples=50)
    predictors = _write_test_sets(bench, first)  # "good" (dqi) and "mixed" (f1)
    for folder in (first, later):
        folder.mkdir(exist_ok=True)
        (folder / "self_assessment.json").write_text('{"seed": 0}\n')
    bench.score(settings, predictors)
    pd.DataFrame({"stage": ["detect train", "train good", "total this session"], "seconds": [400.0, 9.0, 409.0]}) \
        .to_csv(first / "timings.csv", index=False)
    bench.keep(first, dest, settings)
    alone = pd.read_csv(dest / "results.csv")
    # a later session made the same world again and trained one predictor more, a copy of "mixed" under a new name
    (later / "data").mkdir()
    for test_set in bench.TEST_SETS:
        (later / "data" / f"{test_set}.labels.parquet").write_bytes(bench.label_path(first, test_set).read_bytes())
        source = bench.prediction_path(first, predictors[1], test_set)
        path = bench.prediction_path(later, bench.Predictor("late", "f1"), test_set)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(source.read_bytes())
    bench.score(dataclasses.replace(settings, out=str(later)), [bench.Predictor("late", "f1")])
    pd.DataFrame({"stage": ["detect train", "train late", "total this session"], "seconds": [420.0, 30.0, 450.0]}) \
        .to_csv(later / "timings.csv", index=False)
    bench.keep(later, dest, settings)
    merged = pd.read_csv(dest / "results.csv")
    assert merged["predictor"].drop_duplicates().tolist() == ["good", "mixed", "late"]  # the kept order, then new
    pd.testing.assert_frame_equal(merged[merged["predictor"] != "late"].reset_index(drop=True), alone)
    late = merged[merged["predictor"] == "late"].drop(columns="predictor").reset_index(drop=True)
    same = merged[merged["predictor"] == "mixed"].drop(columns="predictor").reset_index(drop=True)
    pd.testing.assert_frame_equal(late, same)  # the same predictions score the same on the same frames
    assert set(pd.read_csv(dest / "target_fit.csv")["predictor"]) == {"good", "mixed", "late"}
    assert "| late | f1 | clean |" in (dest / "results.md").read_text()
    assert pd.read_csv(dest / "timings.csv").values.tolist() == [
        ["detect train", 400.0], ["train good", 9.0], ["train late", 30.0], ["total this session", 409.0]]
    assert not (dest / "roc").exists()  # a kept folder holds no figure
    # another world is refused, and nothing of the kept one changes
    before = (dest / "results.csv").read_bytes()
    (later / "self_assessment.json").write_text('{"seed": 1}\n')
    with pytest.raises(SystemExit, match="another world.*seed"):
        bench.keep(later, dest, settings)
    (later / "self_assessment.json").write_text('{"seed": 0}\n')
    labels = pd.read_parquet(bench.label_path(later, "unseen"))
    labels.loc[0, "f1"] = 0.99
    labels.to_parquet(bench.label_path(later, "unseen"))
    with pytest.raises(SystemExit, match="labels of .*unseen.labels.parquet differ"):
        bench.keep(later, dest, settings)
    assert (dest / "results.csv").read_bytes() == before
