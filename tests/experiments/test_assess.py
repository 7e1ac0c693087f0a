"""dqi.experiments.assess, predictors and settings: what the benchmark skips, trains and reads.

The benchmark itself (minutes even with --quick) runs in tests/experiments/test_command.py; these are the
parts that decide what it skips, what it trains and what it reads, on tiny files the tests write.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from dqi.errors import ConfigError
from dqi.experiments import predictors as bench
from dqi.experiments.layout import RunLayout
from dqi.experiments.settings import DETECTOR_PRESET, RAW_SCORE, Settings


def test_predictors_of_other_branches_are_skipped_until_they_exist():
    table = {p.name: p for p in bench.PREDICTORS}
    assert bench.unavailable(table["spanet_small"]) is None and bench.unavailable(table["oracle_dqi"]) is None
    assert bench.unavailable(table["online_dqi"]) is None
    table2 = ("vit_small", "hyperiqa", "dbcnn", "tres", "spanet_small_no_pe")  # Table 2's rows, an ablation
    assert all(bench.unavailable(table[n]) is None and table[n].target == "dqi" for n in table2)
    assert "not in this checkout" in bench.unavailable(bench.Predictor("x", "dqi", {"model": "no-such-model"}))
    assert "TrainConfig has no" in bench.unavailable(bench.Predictor("x", "f1", {"model": "spanet", "wings": 2}))
    settings = Settings(out="o", iqa="dbcnn", predictors="iqa_f1,saliency")
    # in the order given: the order they run
    assert [(p.name, p.train["model"]) for p in bench.chosen(settings)] == [("iqa_f1", "dbcnn"),
                                                                            ("saliency", "saliency")]
    with pytest.raises(ConfigError, match="unknown --predictors"):
        bench.chosen(Settings(out="o", predictors="spanet_tiny"))


def test_train_configs_share_the_frames_and_the_recipe(tmp_path):
    settings = Settings(out=str(tmp_path), epochs=3, paper_epochs=7, image_size=96)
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


def test_a_finished_run_is_skipped_only_with_the_same_settings(tmp_path):
    settings = Settings(out=str(tmp_path), epochs=3)
    table = {p.name: p for p in bench.PREDICTORS}
    config = bench.train_config(settings, table["spanet_small"])
    run = Path(config.out)
    assert not bench.trained(config)
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {**config.to_dict(), "workers": 9}}))
    (run / "summary.json").write_text("{}")
    assert bench.trained(config)  # loader workers do not change a result
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {**config.to_dict(), "epochs": 20}}))
    with pytest.raises(ConfigError, match="epochs"):
        bench.trained(config)
    closed = bench.train_config(settings, table["saliency"])
    folder = Path(closed.out)
    folder.mkdir(parents=True)
    (folder / "linear.json").write_text("{}")
    (folder / "summary.json").write_text(json.dumps({"train_config": closed.to_dict()}))
    assert bench.trained(closed)
    (folder / "summary.json").write_text(json.dumps({"train_config": {**closed.to_dict(), "target": "f1"}}))
    assert not bench.trained(closed)  # fitted again: seconds, deterministic


def test_the_world_names_the_default_detector_by_its_weights(tmp_path):
    """Two checkpoints are two worlds; `default` and `default:FILE` of the same file are one."""
    from dqi._util.journal import check_manifest
    from dqi.detectors.default.model import DefaultDetectorConfig, build_detector_model, save_detector_checkpoint
    from dqi.detectors.default.training import file_sha256

    for name, convs in (("a.pt", 1), ("b.pt", 2)):
        config = DefaultDetectorConfig(classes=("car",), width=96, height=32, head_convs=convs)
        save_detector_checkpoint(tmp_path / name, build_detector_model(config), config)
    a, b = (Settings(out=str(tmp_path), detector=f"default:{tmp_path / n}").world() for n in ("a.pt", "b.pt"))
    assert a["detector"] == b["detector"] == "default"
    assert a["detector_sha256"] == file_sha256(tmp_path / "a.pt") != b["detector_sha256"]
    other = Settings(out=str(tmp_path), detector="torchvision:fcos_resnet50_fpn").world()
    assert (other["detector"], other["detector_sha256"]) == ("torchvision:fcos_resnet50_fpn", "")
    check_manifest(tmp_path / "self_assessment.json", a)
    with pytest.raises(ConfigError, match="detector_sha256"):
        check_manifest(tmp_path / "self_assessment.json", b)


def test_the_preset_boxes_cut_from_the_raw_output_are_those_detected_at_the_preset(tmp_path):
    """The benchmark detects once down to RAW_SCORE and keeps score >= 0.4 for the labels: on the default
    detector that must give the boxes that detecting at the yolov4 preset gives (NMS commutes with the cut)."""
    from dqi.datasets import open_dataset, read_detections
    from dqi.detectors.command import detect_dataset
    from dqi.experiments import steps
    from dqi.experiments.assess import _threshold
    from dqi.synth import generate

    world = tmp_path / "world"
    generate(world, 6, 7, size=(621, 188), workers=1, progress=False)
    spec = f"kitti:{world}"
    detect_dataset(spec, tmp_path / "preset.json", preset="yolov4", batch_size=3, device="cpu")
    # the options of the benchmark's detect stage
    steps.detect({"dataset": spec, "out": str(tmp_path / "raw.json"), "detector": "default", "batch_size": 8,
                  "preset": DETECTOR_PRESET, "score_threshold": RAW_SCORE, "device": "cpu", "backend": "local"})
    _threshold(world, tmp_path / "raw.json", tmp_path / "cut.json")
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


def test_raw_predictors_read_the_raw_output_and_the_others_the_preset_boxes(tmp_path):
    settings = Settings(out=str(tmp_path))
    table = {p.name: p for p in bench.PREDICTORS}
    data, layout = tmp_path / "data", RunLayout(tmp_path)
    assert bench.train_config(settings, table["detection_summary_raw_f1"]).detections == \
        str(data / "train.raw.detections.json")
    assert bench.train_config(settings, table["detection_summary_f1"]).detections == str(data / "train.detections.json")
    assert bench.detections_of(layout, table["image_detections_raw_f1"], "unseen") == \
        data / "unseen.raw.detections.json"
    assert bench.detections_of(layout, table["confidence"], "unseen") == data / "unseen.detections.json"
