"""dqi.experiments.flip: the mirror's boxes, their agreement with the frame's, and the study on a tiny
self-assessment folder (real frames and labels, the shipped default detector on the mirrored frames)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dqi.errors import ConfigError, DataError
from dqi.experiments import flip
from dqi.types import Boxes
from tests.experiments.test_ceiling import _folder


def _boxes(*rows):
    xyxy = np.array([r[:4] for r in rows], np.float32).reshape(-1, 4)
    return Boxes(xyxy, np.array([r[4] for r in rows], np.float32), tuple("car" for _ in rows))


def test_a_mirrored_box_comes_back_where_it_was():
    boxes = _boxes((10, 5, 30, 25, 0.9), (0, 0, 100, 50, 0.5))
    once = flip.mirrored(boxes, 100)
    np.testing.assert_allclose(once.xyxy, [[70, 5, 90, 25], [0, 0, 100, 50]])
    np.testing.assert_allclose(flip.mirrored(once, 100).xyxy, boxes.xyxy)
    assert once.labels == boxes.labels and np.array_equal(once.scores, boxes.scores)


def test_agreement_of_two_looks():
    a = _boxes((10, 10, 50, 50, 0.9), (60, 10, 100, 50, 0.6))
    same = flip.agreement(a, a)
    assert same == {"flip_agreement": 1.0, "flip_iou": 1.0, "flip_score_gap": 0.0, "flip_unmatched": 0.0,
                    "flip_count_gap": 0.0, "tta_mean_score": pytest.approx(0.75)}
    # the mirror finds the first object slightly moved (IoU 0.82) at 0.7, misses the second, adds one far away
    b = _boxes((12, 10, 52, 50, 0.7), (200, 10, 240, 50, 0.5))
    seen = flip.agreement(a, b)
    assert seen["flip_agreement"] == pytest.approx(2 * 1 / 4) and seen["flip_unmatched"] == pytest.approx(2 / 4)
    assert seen["flip_iou"] == pytest.approx(38 * 40 / (2 * 1600 - 38 * 40))
    assert seen["flip_score_gap"] == pytest.approx(0.2) and seen["flip_count_gap"] == 0.0
    assert seen["tta_mean_score"] == pytest.approx((0.9 + 0.6 + 0.7 + 0.5) / 4)
    # a box matches at most one box; under IoU 0.5 nothing matches
    assert flip.agreement(_boxes((0, 0, 10, 10, 0.9)), _boxes((0, 0, 10, 10, 0.8), (0, 0, 10, 10, 0.7)))[
        "flip_unmatched"] == pytest.approx(1 / 3)
    assert flip.agreement(_boxes((0, 0, 10, 10, 0.9)), _boxes((6, 0, 16, 10, 0.9)))["flip_agreement"] == 0.0
    empty = flip.agreement(Boxes.empty(), Boxes.empty())
    assert empty["flip_agreement"] == 1.0 and empty["tta_mean_score"] == 0.0
    lonely = flip.agreement(a, Boxes.empty())
    assert (lonely["flip_agreement"], lonely["flip_unmatched"], lonely["flip_count_gap"]) == (0.0, 1.0, 2.0)


def test_the_study_journals_the_mirror_and_scores_every_test_set(tmp_path):
    from dqi.detectors import create_detector

    run = _folder(tmp_path / "run")
    detector = create_detector("default", preset=flip.PRESET)
    result = flip.study(run, detector, resamples=50, seed=0)
    assert set(result["test_set"]) == {"clean", "degraded", "unseen"}
    assert len(result) == len(flip.feature_sets([])) * 3
    baseline = result[result["features"] == "mean_score"]
    assert (baseline["auroc_gain"] == 0).all()  # the baseline against itself
    lines = (run / "flip" / "clean.jsonl").read_text().splitlines()
    header, rows = json.loads(lines[0]), [json.loads(line) for line in lines[1:]]
    assert header == {"dqi_flip_journal": 1, "detector": "default", "preset": "yolov4", "match_iou": 0.5}
    assert len(rows) == 16 and all(0 <= r["flip_agreement"] <= 1 for r in rows)
    assert "| mean_score+flip | clean | 16 |" in (run / "flip" / "results.md").read_text()
    # a killed run: a cut last line and missing frames are detected again, the others read back
    (run / "flip" / "clean.jsonl").write_text("\n".join(lines[:5]) + "\n" + lines[5][:10])
    table = flip.flip_features(run, "clean", detector)
    assert len(table) == 16 and table.set_index("frame_id").loc[rows[0]["frame_id"], "flip_iou"] == rows[0]["flip_iou"]
    again = [line for line in (run / "flip" / "clean.jsonl").read_text().splitlines() if '"frame_id"' in line]
    assert sum(1 for line in again if line.endswith("}")) == 16  # every frame on a whole line of its own
    # a journal of other settings is refused, not mixed in
    from dqi.detectors.default.model import DEFAULT_WEIGHTS

    other = create_detector(f"default:{DEFAULT_WEIGHTS}", preset=flip.PRESET)  # the same file, named otherwise
    with pytest.raises(ConfigError, match="other settings"):
        flip.flip_features(run, "clean", other)


def test_a_second_detector_is_the_second_look(tmp_path):
    from dqi.detectors import create_detector
    from dqi.detectors.default.model import DEFAULT_WEIGHTS

    a = _boxes((10, 10, 50, 50, 0.9), (60, 10, 100, 50, 0.6))
    named = flip.agreement(a, _boxes((12, 10, 52, 50, 0.7)), "second")
    assert tuple(named) == flip.look_features("second") == (
        "second_agreement", "second_iou", "second_score_gap", "second_unmatched", "second_count_gap",
        "second_pooled_score")
    assert named["second_agreement"] == pytest.approx(2 / 3) and named["second_pooled_score"] == pytest.approx(2.2 / 3)
    run = _folder(tmp_path / "run")
    detector = create_detector(f"default:{DEFAULT_WEIGHTS}", preset=flip.PRESET)
    table = flip.flip_features(run, "clean", detector, mirror=False).set_index("frame_id")
    assert len(table) == 16 and not (run / "flip").exists()
    # each row: the run's own boxes against the second detector's on the frame itself, not mirrored
    from dqi._util.images import read_bgr
    from dqi.datasets import open_dataset, read_detections
    from dqi.quality.labels import read_labels

    labels = read_labels(run / "data" / "clean.labels.parquet", required=("frame_id", "image_path"))
    own = read_detections(run / "data" / "clean.detections.json", open_dataset(f"kitti:{run / 'world' / 'test_clean'}"))
    for frame_id, image_path in list(zip(labels["frame_id"].astype(str), labels["image_path"], strict=True))[:3]:
        boxes = detector.detect([read_bgr(image_path)])[0]
        expected = flip.agreement(own.get(frame_id, Boxes.empty()), boxes, "second")
        assert table.loc[frame_id].to_dict() == pytest.approx(expected)
    header = json.loads((run / "second" / "clean.jsonl").read_text().splitlines()[0])
    assert header == {"dqi_second_look_journal": 1, "detector": f"default:{DEFAULT_WEIGHTS}", "preset": "yolov4",
                      "match_iou": 0.5}
    # a journal the study cannot read (the old header-less kind) is refused, and dropped with restart
    (run / "second" / "train.jsonl").write_text('{"frame_id": "000000", "second_iou": 1.0}\n')
    with pytest.raises(DataError, match="not a dqi second look journal"):
        flip.study(run, detector, resamples=50, seed=0, mirror=False)
    result = flip.study(run, detector, resamples=50, seed=0, mirror=False, restart=True)
    assert set(result["features"]) == set(flip.feature_sets([], "second"))
    assert "| mean_score+second | unseen | 16 |" in (run / "second" / "results.md").read_text()
