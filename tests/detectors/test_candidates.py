"""Pre-NMS candidate statistics (`dqi.detectors.candidates`): a hand-made set whose clusters are worked out by
hand, the suppressor rule against a greedy NMS that records who suppressed whom, default-fast's boxes with
the statistics on, and `dqi detect --candidates` end to end (resumed, refused for a detector without them,
bad files)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dqi.cli import main
from dqi.detectors.base import batched_nms
from dqi.detectors.candidates import CANDIDATE_STATISTICS, LEVEL_SCORES, LEVELS, Candidates, candidate_statistics
from dqi.detectors.command import detections_journal, read_candidates
from dqi.errors import DataError


def _candidates(xyxy, scores, classes) -> Candidates:
    n = len(scores)
    return Candidates(np.asarray(xyxy, np.float32).reshape(-1, 4), np.asarray(scores, np.float32),
                      np.asarray(classes, np.int64), np.zeros(n, np.int64), np.zeros(LEVELS),
                      np.zeros((LEVELS, len(LEVEL_SCORES))))


# final A (class 1) absorbs a1, a2 and, when NMS ignores classes, c (class 2); final B (class 2) absorbs b1;
# o overlaps nothing: an orphan. IoUs: a1-A 90/110, a2-A 80/100, c-A 80/120, b1-B 180/200.
HAND = _candidates([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 8], [50, 50, 60, 70], [50, 50, 60, 68],
                    [100, 100, 110, 110], [2, 0, 12, 10]],
                   [0.9, 0.6, 0.3, 0.45, 0.2, 0.1, 0.5], [1, 1, 1, 2, 2, 1, 2])
FINAL = np.array([0, 3])  # A, B


def test_hand_made_clusters_class_agnostic():
    values = candidate_statistics(HAND, FINAL, nms_iou=0.5, class_agnostic=True)
    assert tuple(values) == CANDIDATE_STATISTICS
    assert (values["cand_n"], values["cand_n_final"], values["cand_n_strong"]) == (7, 2, 2)
    assert values["cand_n_orphans"] == 1 and values["cand_orphan_score_max"] == pytest.approx(0.1)
    # A: 3 suppressed, scores {0.9, 0.6, 0.3, 0.5}; B: 1 suppressed, scores {0.45, 0.2}
    assert values["cand_all_suppressed_sum"] == 4
    assert (values["cand_all_suppressed_min"], values["cand_all_suppressed_max"]) == (1, 3)
    assert values["cand_all_score_mean_max"] == pytest.approx(np.mean([0.9, 0.6, 0.3, 0.5]), abs=1e-6)
    assert values["cand_all_score_mean_min"] == pytest.approx(0.325, abs=1e-6)
    assert values["cand_all_score_std_max"] == pytest.approx(np.std([0.9, 0.6, 0.3, 0.5]), abs=1e-6)
    assert values["cand_all_score_min_min"] == pytest.approx(0.2, abs=1e-6)
    assert values["cand_all_iou_min_min"] == pytest.approx(80 / 120)
    assert values["cand_all_iou_mean_max"] == pytest.approx(0.9)  # B's one IoU
    assert values["cand_all_iou_mean_min"] == pytest.approx((90 / 110 + 80 / 100 + 80 / 120) / 3)
    # B's cluster: only y2 moves (70, 68): corner stds (0, 0, 0, 1) / sqrt(10 * 20); log sqrt(area) 200 vs 180
    assert values["cand_all_corner_spread_min"] == pytest.approx(0.25 / np.sqrt(200))
    assert values["cand_all_size_spread_min"] == pytest.approx(0.25 * np.log(200 / 180))
    # both finals score >= 0.4: the strong group is the same
    assert all(values[name.replace("_all_", "_strong_")] == values[name] for name in values if "_all_" in name)


def test_hand_made_clusters_class_wise_and_strong_group():
    values = candidate_statistics(HAND, FINAL, nms_iou=0.5, class_agnostic=False)
    # c (class 2) may not be suppressed by A (class 1) and overlaps no class-2 final: an orphan now
    assert values["cand_n_orphans"] == 2 and values["cand_orphan_score_max"] == pytest.approx(0.5)
    assert values["cand_all_suppressed_sum"] == 3 and values["cand_all_suppressed_max"] == 2
    # B drops out of the strong group at a final score of 0.3
    lower = _candidates(HAND.xyxy, np.where(np.arange(7) == 3, 0.3, HAND.scores), HAND.classes)
    values = candidate_statistics(lower, FINAL, nms_iou=0.5, class_agnostic=False)
    assert values["cand_n_strong"] == 1 and values["cand_strong_suppressed_sum"] == 2
    assert values["cand_strong_iou_min_min"] == pytest.approx(0.8)


def test_a_candidate_belongs_to_the_best_scoring_final_it_overlaps():
    # x overlaps D (IoU 80/120) more than A (70/130), but A scores higher: in greedy NMS A suppressed it
    found = _candidates([[0, 0, 10, 10], [5, 0, 15, 10], [3, 0, 13, 10]], [0.9, 0.7, 0.6], [1, 1, 1])
    values = candidate_statistics(found, np.array([0, 1]), nms_iou=0.5, class_agnostic=False)
    assert values["cand_all_suppressed_max"] == 1 and values["cand_all_suppressed_min"] == 0
    assert values["cand_all_iou_min_min"] == pytest.approx(70 / 130)


def _greedy_suppressors(xyxy, scores, classes, iou):
    """{suppressed candidate: the kept box that suppressed it}, a plain greedy NMS within classes."""
    from dqi.detectors.metrics import box_iou

    order, owner, alive = list(np.argsort(-scores, kind="stable")), {}, set(range(len(scores)))
    for best in order:
        if best not in alive:
            continue
        for other in order:
            if other in alive and other != best and classes[other] == classes[best] \
                    and box_iou(xyxy[best:best + 1], xyxy[other:other + 1])[0, 0] > iou:
                alive.discard(other)
                owner[other] = best
        alive.discard(best)
    return owner


def test_suppressed_counts_match_greedy_nms_on_random_candidates():
    rng = np.random.default_rng(0)
    corners = rng.uniform(0, 80, (60, 2))
    xyxy = np.hstack([corners, corners + rng.uniform(5, 30, (60, 2))]).astype(np.float32)
    scores = rng.uniform(0.05, 1, 60).astype(np.float32)
    classes = rng.integers(0, 2, 60)
    keep = batched_nms(xyxy, scores, classes, 0.4)
    values = candidate_statistics(_candidates(xyxy, scores, classes), keep, nms_iou=0.4, class_agnostic=False)
    owner = _greedy_suppressors(xyxy, scores, classes, 0.4)
    counts = [sum(1 for o in owner.values() if o == k) for k in keep]
    assert values["cand_n_orphans"] == 0 and values["cand_all_suppressed_sum"] == len(owner) == 60 - len(keep)
    assert (values["cand_all_suppressed_max"], values["cand_all_suppressed_mean"]) == \
        (max(counts), pytest.approx(np.mean(counts)))


def test_no_final_box_and_bad_input():
    values = candidate_statistics(HAND, np.zeros(0, np.int64), nms_iou=0.5, class_agnostic=True)
    assert values["cand_n_orphans"] == 7 and values["cand_all_suppressed_sum"] == 0
    assert values["cand_all_score_mean_mean"] == 0.0 and values["cand_n_final"] == 0
    with pytest.raises(DataError, match="distinct indices"):
        candidate_statistics(HAND, np.array([0, 0]), nms_iou=0.5, class_agnostic=True)
    with pytest.raises(DataError, match="distinct indices"):
        candidate_statistics(HAND, np.array([7]), nms_iou=0.5, class_agnostic=True)
    with pytest.raises(DataError, match="one set of"):
        Candidates(np.zeros((3, 4)), np.zeros(2), np.zeros(3), np.zeros(3), np.zeros(LEVELS),
                   np.zeros((LEVELS, len(LEVEL_SCORES))))
    with pytest.raises(DataError, match="finite"):
        _candidates([[0, 0, np.nan, 1]], [0.5], [1])


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Four 621x188 frames of seed 7 (a seed no detector trained on) and a black one."""
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    images = load_scenes(generate_scenes(tmp_path_factory.mktemp("scenes"), 4, 7, (621, 188)))[0]
    return [*images, np.zeros((188, 621, 3), np.uint8)]


def test_default_fast_boxes_unchanged_with_candidates(scenes):
    from dqi.detectors.default.runtime import DEFAULT_ONNX, DefaultOnnxDetector

    detector = DefaultOnnxDetector(DEFAULT_ONNX, score_threshold=0.05, nms_iou=0.45, threads=1)
    plain = detector.detect(scenes)
    paired = detector.detect_candidates(scenes)
    assert sum(len(b) for b in plain) > 10
    for boxes, (same, values) in zip(plain, paired):
        assert boxes.xyxy.tobytes() == same.xyxy.tobytes() and boxes.scores.tobytes() == same.scores.tobytes()
        assert boxes.labels == same.labels and tuple(values) == CANDIDATE_STATISTICS
        assert values["cand_n_final"] == len(boxes)
        assert values["cand_n"] == values["cand_n_final"] + values["cand_all_suppressed_sum"] + values["cand_n_orphans"]
        assert values["cand_best_score"] >= (boxes.scores.max() if len(boxes) else 0) - 1e-6
    # at a threshold nothing passes, the frame has no box but its best score is still there
    strict = DefaultOnnxDetector(DEFAULT_ONNX, score_threshold=0.999, threads=1)
    boxes, values = strict.detect_candidates(scenes[:1])[0]
    assert len(boxes) == 0 and values["cand_n"] == 0 and 0 < values["cand_best_score"] < 0.999
    assert values["cand_best_score"] == max(values[f"cand_p{level}_max"] for level in range(3, 8))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    assert main(["synth", "--out", str(root / "kitti"), "--n", "4", "--seed", "3", "--size", "320x96",
                 "--workers", "1", "--no-progress"]) == 0
    return root / "kitti"


def test_detect_candidates_writes_the_table_and_resumes(world, tmp_path, capsys):
    args = ["detect", "--dataset", f"kitti:{world}", "--detector", "default-fast", "--score-threshold", "0.05",
            "--batch-size", "2"]
    whole = tmp_path / "whole"
    assert main([*args, "--out", str(whole / "d.json"), "--candidates", str(whole / "c.csv")]) == 0
    table = read_candidates(whole / "c.csv")
    assert list(table.columns) == list(CANDIDATE_STATISTICS) and len(table) == 4
    boxes = {}
    for entry in json.loads((whole / "d.json").read_text()):
        boxes[entry["image_id"]] = boxes.get(entry["image_id"], 0) + 1
    assert sorted(table["cand_n_final"].astype(int)) == sorted(boxes.get(i, 0) for i in range(4))

    # a run cut after two frames, then resumed, writes the same table as the unbroken one
    part = tmp_path / "part"
    assert main([*args, "--out", str(part / "d.json"), "--candidates", str(part / "c.csv"), "--limit", "2"]) == 0
    assert len(read_candidates(part / "c.csv")) == 2
    assert main([*args, "--out", str(part / "d.json"), "--candidates", str(part / "c.csv")]) == 0
    assert (part / "c.csv").read_bytes() == (whole / "c.csv").read_bytes()
    assert (part / "d.json").read_bytes() == (whole / "d.json").read_bytes()

    # the same journal without --candidates is refused (other settings), and a record without them is named
    capsys.readouterr()
    assert main([*args, "--out", str(part / "d.json")]) == 2
    assert "other settings (candidates" in capsys.readouterr().err
    journal = detections_journal(part / "d.json")
    lines = journal.read_text().splitlines()
    record = json.loads(lines[1])
    del record["candidates"]
    journal.write_text("\n".join([lines[0], json.dumps(record), *lines[2:]]) + "\n")
    assert main([*args, "--out", str(part / "d.json"), "--candidates", str(part / "c.csv")]) == 2
    assert "candidate statistics missing or of another version" in capsys.readouterr().err


def test_detect_candidates_needs_a_detector_that_gives_them(world, tmp_path, capsys):
    dets = tmp_path / "d.json"
    assert main(["detect", "--dataset", f"kitti:{world}", "--detector", "default-fast", "--out", str(dets),
                 "--limit", "1"]) == 0
    capsys.readouterr()
    assert main(["detect", "--dataset", f"kitti:{world}", "--detector", f"file:{dets}", "--out",
                 str(tmp_path / "e.json"), "--candidates", str(tmp_path / "c.csv")]) == 2
    assert "--candidates needs a detector that gives its candidates" in capsys.readouterr().err
    assert not (tmp_path / "c.csv").exists()


def test_read_candidates_names_a_bad_file(tmp_path):
    path = tmp_path / "c.csv"
    with pytest.raises(DataError, match="not found"):
        read_candidates(path)
    path.write_text("frame_id,cand_n\n000001,3\n")
    with pytest.raises(DataError, match="missing cand_n_final"):
        read_candidates(path)
    header = ",".join(["frame_id", *CANDIDATE_STATISTICS])
    row = ",".join(["000001", *["1"] * len(CANDIDATE_STATISTICS)])
    path.write_text(f"{header}\n{row}\n{row}\n")
    with pytest.raises(DataError, match="appears twice"):
        read_candidates(path)
    path.write_text(f"{header}\n{row.replace(',1', ',x', 1)}\n")
    with pytest.raises(DataError, match="not a number"):
        read_candidates(path)
    path.write_text(f"{header}\n{row.replace(',1', ',inf', 1)}\n")
    with pytest.raises(DataError, match="finite"):
        read_candidates(path)
