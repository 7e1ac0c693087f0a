"""dqi.experiments.failure_kinds on a tiny self-assessment folder the test builds, with errors it controls."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dqi.cli import main
from dqi.datasets import open_dataset
from dqi.datasets.detections import write_coco_results
from dqi.experiments import failure_kinds as kinds
from dqi.quality.labeling import label_dataset
from dqi.synth import generate
from dqi.types import Boxes


def _folder(root: Path) -> tuple[Path, dict]:
    """Three test sets of the same 12 scenes. Even frames: every object found at 0.9, plus the first object
    again at 0.8 under another class (a class error, gone with one label per object). Odd frames: one object
    at 0.45, the rest missed. Returns the folder and, per frame, (false positives, objects missed)."""
    world = root / "world"
    generate(world / "test_clean", 12, 5, size=(310, 94), workers=1, progress=False)
    for name in ("test_degraded", "test_unseen"):
        shutil.copytree(world / "test_clean", world / name)
    expected = {}
    for name in ("clean", "degraded", "unseen"):
        folder = world / f"test_{name}"
        dataset = open_dataset(f"kitti:{folder}")
        found = {}
        for index, frame in enumerate(dataset):
            truth = dataset.ground_truth(frame)
            counted = ~truth.ignore
            xyxy, labels = truth.xyxy[counted], [label for label, c in zip(truth.labels, counted) if c]
            if index % 2 == 0 and len(labels):
                other = "truck" if labels[0] != "truck" else "car"
                scores = np.r_[np.full(len(labels), 0.9), 0.8].astype(np.float32)
                boxes = Boxes(np.concatenate([xyxy, xyxy[:1]]), scores, [*labels, other])
                expected[frame.frame_id] = (1, 0)
            else:
                keep = min(1, len(labels))
                boxes = Boxes(xyxy[:keep], np.full(keep, 0.45, np.float32), labels[:keep])
                expected[frame.frame_id] = (0, len(labels) - keep)
            found[frame.frame_id] = boxes
        detections = root / "data" / f"{name}.detections.json"
        detections.parent.mkdir(parents=True, exist_ok=True)
        write_coco_results(detections, found, dataset)
        label_dataset(f"kitti:{folder}", detections, root / "data" / f"{name}.labels.parquet", workers=1,
                      progress=False)
    return root, expected


def test_error_kinds_of_failing_and_passing_frames(tmp_path):
    run, expected = _folder(tmp_path / "run")
    table = kinds.study(run)
    assert len(table) == 6 and set(table["test_set"]) == {"clean", "degraded", "unseen"}
    labels = pd.read_parquet(run / "data" / "clean.labels.parquet").set_index("frame_id")
    row = table[(table["test_set"] == "clean")].set_index("frames")
    failing = labels.index[labels["f1"] < 0.5]
    assert row.loc["failing", "n"] == len(failing) and row.loc["passing", "n"] == len(labels) - len(failing)
    assert 0 < len(failing) < len(labels)
    # every false positive is the class error the test made; the missed objects are the odd frames' rest
    for group, frames in (("failing", failing), ("passing", labels.index.difference(failing))):
        made = sum(expected[f][0] for f in frames)
        assert row.loc[group, "fp_class"] == (1.0 if made else 0.0)
        assert row.loc[group, ["fp_duplicate", "fp_localisation", "fp_both", "fp_background"]].sum() == 0.0
        assert row.loc[group, "missed_per_frame"] == pytest.approx(np.mean([expected[f][1] for f in frames]))
    # one label per object removes the class errors: every frame's precision becomes 1
    assert row.loc["passing", "precision"] < 1.0
    assert (table["precision_one_label"] == 1.0).all()
    assert (run / "failure_kinds" / "results.md").read_text().count("| clean |") == 2


def test_a_folder_without_the_benchmarks_data_is_refused(tmp_path, capsys):
    assert main(["assess", "--out", str(tmp_path), "--failure-kinds"]) == 2
    assert f"clean.labels.parquet is missing: run `dqi assess --out {tmp_path}` first" in capsys.readouterr().err
