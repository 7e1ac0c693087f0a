"""dqi.experiments.ceiling on a tiny self-assessment folder the test builds: real frames, labels and detections."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from dqi.cli import main
from dqi.datasets import open_dataset, read_detections
from dqi.datasets.detections import write_coco_results
from dqi.experiments import ceiling
from dqi.quality.labeling import label_dataset
from dqi.synth import generate
from dqi.types import Boxes


def _folder(root: Path, raw: bool = False) -> Path:
    """A run folder as the benchmark leaves it: four datasets of the same 16 scenes, detected and labelled.

    The detector is a rule the test controls: every object found at score 0.9 on even frames; on odd
    frames one object at score 0.45 and the rest missed, so odd frames with several objects fail (F1 < 0.5).
    With `raw`, the raw output (SET.raw.detections.json) also holds each missed object at score 0.3.
    """
    world = root / "world"
    generate(world / "train", 16, 3, size=(310, 94), workers=1, progress=False)
    for name in ("test_clean", "test_degraded", "test_unseen"):
        shutil.copytree(world / "train", world / name)
    for name, folder in (("train", "train"), ("clean", "test_clean"), ("degraded", "test_degraded"),
                         ("unseen", "test_unseen")):
        dataset = open_dataset(f"kitti:{world / folder}")
        found = {}
        for index, frame in enumerate(dataset):
            truth = dataset.ground_truth(frame)
            keep = len(truth) if index % 2 == 0 else min(1, len(truth))
            score = 0.9 if index % 2 == 0 else 0.45
            found[frame.frame_id] = Boxes(truth.xyxy[:keep], np.full(keep, score, np.float32), truth.labels[:keep])
        detections = root / "data" / f"{name}.detections.json"
        detections.parent.mkdir(parents=True, exist_ok=True)
        write_coco_results(detections, found, dataset)
        if raw:
            everything = {}
            for frame in dataset:
                truth, kept = dataset.ground_truth(frame), found[frame.frame_id]
                scores = np.concatenate([kept.scores, np.full(len(truth) - len(kept), 0.3, np.float32)])
                everything[frame.frame_id] = Boxes(truth.xyxy, scores, truth.labels)
            write_coco_results(root / "data" / f"{name}.raw.detections.json", everything, dataset)
        label_dataset(f"kitti:{world / folder}", detections, root / "data" / f"{name}.labels.parquet", workers=1,
                      progress=False)
    return root


def test_ceiling_fits_on_train_frames_and_scores_every_test_set(tmp_path):
    run = _folder(tmp_path / "run")
    result = ceiling.study(run, resamples=50, seed=0)
    assert len(result) == 4 * 2 * 3  # feature sets x classifiers x test sets
    assert set(result["test_set"]) == {"clean", "degraded", "unseen"}
    assert result.loc[result["features"] == "detections+true_count", "needs_ground_truth"].all()
    assert not result.loc[result["features"] != "detections+true_count", "needs_ground_truth"].any()
    failing = result["n_failing"].iloc[0]
    assert 0 < failing < result["n"].iloc[0]
    # the rule's failing frames are the low-score ones: the mean score separates them (the test sets are the
    # training scenes, so this is a check of the plumbing and of the sign, not a result)
    row = result[(result["features"] == "mean_score") & (result["classifier"] == "logistic")].iloc[0]
    assert row["auroc"] > 0.9 and row["auroc_lo"] <= row["auroc"] <= row["auroc_hi"]
    assert (run / "ceiling" / "results.csv").is_file() and "| mean_score | logistic |" in \
        (run / "ceiling" / "results.md").read_text()
    cache = run / "ceiling" / "features_train.parquet"
    stamp = cache.stat().st_mtime_ns
    again = ceiling.study(run, resamples=50, seed=0)  # the cached features are read, not rebuilt
    assert cache.stat().st_mtime_ns == stamp
    assert again["auroc"].to_numpy() == pytest.approx(result["auroc"].to_numpy())


def test_a_folder_without_the_benchmarks_data_is_refused(tmp_path, capsys):
    assert main(["assess", "--out", str(tmp_path), "--ceiling"]) == 2
    assert f"train.labels.parquet is missing: run `dqi assess --out {tmp_path}` first" in capsys.readouterr().err


def test_the_raw_output_adds_its_feature_sets(tmp_path):
    run = _folder(tmp_path / "run", raw=True)
    train = ceiling.features(run, "train")
    dataset = open_dataset(f"kitti:{run / 'world' / 'train'}")
    raw = read_detections(run / "data" / "train.raw.detections.json", dataset)
    low = [int(((raw[f].scores >= 0.2) & (raw[f].scores < 0.4)).sum()) if f in raw else 0 for f in train["frame_id"]]
    # the 0.2-0.4 bin of the raw output counts the boxes the preset's 0.4 dropped: here the missed objects
    assert train["raw_score_hist_1"].tolist() == pytest.approx(low) and sum(low) > 20
    assert train["score_hist_1"].sum() == 0
    result = ceiling.study(run, resamples=50, seed=0)
    assert len(result) == 8 * 2 * 3
    assert {"raw_mean_score", "raw_detections", "raw_detections+image", "raw_detections+true_count"} <= \
        set(result["features"])
    assert result.loc[result["features"] == "raw_detections+true_count", "needs_ground_truth"].all()
