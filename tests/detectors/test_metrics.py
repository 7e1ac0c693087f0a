"""dqi.detectors.metrics: the two APs by hand, KITTI's evaluation rules on hand-worked frames, and the
per-frame AP against pycocotools' own COCOeval (the reference, within 1e-6)."""

from __future__ import annotations

import contextlib
import io
import math
import subprocess
import sys

import numpy as np
import pytest

from dqi.detectors.metrics import (
    FALSE_POSITIVE,
    IGNORED,
    TRUE_POSITIVE,
    ap_coco101,
    ap_voc_all_point,
    box_ioa,
    box_iou,
    detection_stats,
    kitti_rules,
    match_detections,
)
from dqi.errors import ConfigError
from dqi.types import Boxes, GroundTruth


def boxes(xyxy, scores, labels) -> Boxes:
    return Boxes(np.array(xyxy, np.float32).reshape(-1, 4), np.array(scores, np.float32), tuple(labels))


def truth(xyxy, labels, *, ignore=None, occlusion=None, truncation=None, source=None) -> GroundTruth:
    n = len(labels)
    return GroundTruth(np.array(xyxy, np.float32).reshape(-1, 4), tuple(labels),
                       ignore=None if ignore is None else np.array(ignore, bool),
                       occlusion=np.zeros(n) if occlusion is None else np.array(occlusion, np.float32),
                       truncation=np.zeros(n) if truncation is None else np.array(truncation, np.float32),
                       source_labels=source)


def outcomes(detections, ground_truth, **kwargs) -> list[int]:
    return match_detections(detections, ground_truth, **kwargs).outcome.tolist()


# ---------------------------------------------------------------- overlaps and the two APs

def test_iou_and_intersection_over_the_detection_area():
    assert box_iou([[0, 0, 10, 10]], [[5, 0, 15, 10]])[0, 0] == pytest.approx(50 / 150)
    assert box_iou([[0, 0, 10, 10]], [[20, 20, 30, 30]])[0, 0] == 0.0
    # a 10x10 detection inside a 100x100 region: IoU 0.01, but all of it lies in the region
    assert box_ioa([[10, 10, 20, 20]], [[0, 0, 100, 100]])[0, 0] == 1.0
    assert box_ioa([[0, 0, 10, 10]], [[5, 0, 100, 100]])[0, 0] == pytest.approx(0.5)
    assert box_ioa([[5, 5, 5, 9]], [[0, 0, 10, 10]])[0, 0] == 0.0  # zero area: 0, never NaN
    assert box_iou(np.zeros((0, 4)), [[0, 0, 1, 1]]).shape == (0, 1)


def test_the_two_aps_differ_by_rule_on_one_ranking():
    # ranked TP, FP, TP of 2 objects: precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1
    scores, hits = [0.9, 0.8, 0.7], [True, False, True]
    assert ap_voc_all_point(scores, hits, 2) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3, abs=1e-12)
    assert ap_coco101(scores, hits, 2) == pytest.approx((51 * 1 + 50 * 2 / 3) / 101, abs=1e-12)
    # one object of three found first: VOC counts recall 1/3 exactly, COCO the 34 points 0 .. 0.33
    assert ap_voc_all_point([0.5], [True], 3) == pytest.approx(1 / 3, abs=1e-12)
    assert ap_coco101([0.5], [True], 3) == pytest.approx(34 / 101, abs=1e-12)
    assert math.isnan(ap_voc_all_point([0.5], [False], 0)) and ap_coco101([0.5], [False], 0) == 0.0
    assert ap_coco101([], [], 0) == 1.0 and ap_voc_all_point([], [], 2) == 0.0 == ap_coco101([], [], 2)


# ---------------------------------------------------------------- KITTI's rules, one hand-worked frame each

CAR = [0, 0, 40, 30]  # 30 px tall: counted at moderate and hard (>= 25), not at easy (>= 40)


def test_difficulty_height_cut():
    frame = truth([CAR], ["car"])
    found = boxes([[1, 0, 40, 30]], [0.9], ["car"])
    for level, want in (("easy", IGNORED), ("moderate", TRUE_POSITIVE), ("hard", TRUE_POSITIVE)):
        assert outcomes(found, frame, rules=kitti_rules(level)) == [want], level
    easy = kitti_rules("easy")
    assert match_detections(found, frame, rules=easy).n_gt == 0
    # an undetected object outside the level is not a miss either
    stats = detection_stats(Boxes.empty(), frame, rules=easy)
    assert (stats.n_gt, stats.fn, stats.recall) == (0, 0, 1.0)
    assert detection_stats(Boxes.empty(), frame).fn == 1  # the paper's default: every object counts


@pytest.mark.parametrize("occlusion, truncation, counted_at", [
    (0, 0.10, {"easy", "moderate", "hard"}),
    (1, 0.10, {"moderate", "hard"}),        # partly occluded: max occlusion 0 / 1 / 2
    (2, 0.10, {"hard"}),
    (3, 0.00, set()),                       # unknown occlusion: in no level
    (0, 0.20, {"moderate", "hard"}),        # max truncation 0.15 / 0.3 / 0.5
    (0, 0.40, {"hard"}),
    (0, 0.60, set()),
    (math.nan, math.nan, {"easy", "moderate", "hard"}),  # unknown (-1 in the devkit) passes, as there
])
def test_difficulty_occlusion_and_truncation_cuts(occlusion, truncation, counted_at):
    tall = [0, 0, 40, 45]
    frame = truth([tall], ["car"], occlusion=[occlusion], truncation=[truncation])
    found = boxes([tall], [0.9], ["car"])
    for level in ("easy", "moderate", "hard"):
        matching = match_detections(found, frame, rules=kitti_rules(level))
        want = TRUE_POSITIVE if level in counted_at else IGNORED
        assert (matching.outcome.tolist(), matching.n_gt) == ([want], int(level in counted_at)), level


def test_low_detections_are_never_false_positives_and_neutralise_what_they_take():
    moderate = kitti_rules("moderate")
    frame = truth([[0, 0, 40, 26], [100, 0, 140, 50]], ["car", "car"])
    low_on_object = [0, 2, 40, 26]      # 24 px tall, IoU 24/26 with the 26-px car
    low_on_nothing = [200, 0, 220, 20]  # 20 px tall, nothing there
    detections = boxes([low_on_object, low_on_nothing], [0.9, 0.8], ["car", "car"])
    matching = match_detections(detections, frame, rules=moderate)
    assert matching.outcome.tolist() == [IGNORED, IGNORED]
    assert matching.counted.tolist() == [False, True]  # the car the low box took counts neither way
    stats = detection_stats(detections, frame, rules=moderate)
    assert (stats.n_gt, stats.tp, stats.fp, stats.fn) == (1, 0, 0, 1)
    assert outcomes(detections, frame) == [TRUE_POSITIVE, FALSE_POSITIVE]


def test_person_sitting_is_neutral():
    frame = truth([[0, 0, 20, 50], [50, 0, 70, 50]], ["pedestrian", "pedestrian"],
                  source=["Person_sitting", "Pedestrian"])
    detections = boxes([[0, 0, 20, 50]], [0.9], ["pedestrian"])
    for level in ("easy", "moderate", "hard"):
        stats = detection_stats(detections, frame, rules=kitti_rules(level))
        assert (stats.n_gt, stats.tp, stats.fp, stats.fn) == (1, 0, 0, 1), level
    stats = detection_stats(detections, frame)  # by default Person_sitting is a pedestrian like any other
    assert (stats.n_gt, stats.tp, stats.fp, stats.fn) == (2, 1, 0, 1)


def test_car_and_van_are_neighbours():
    hard = kitti_rules("hard")
    frame = truth([[0, 0, 40, 30], [100, 0, 150, 40]], ["car", "van"])
    detections = boxes([[0, 0, 40, 30], [100, 0, 150, 40], [200, 0, 240, 30]], [0.9, 0.8, 0.7],
                       ["van", "car", "van"])
    # a van on the car and a car on the van: neither TP nor FP; a van on nothing stays a false positive
    assert outcomes(detections, frame, rules=hard) == [IGNORED, IGNORED, FALSE_POSITIVE]
    stats = detection_stats(detections, frame, rules=hard)
    assert (stats.n_gt, stats.tp, stats.fp, stats.fn) == (2, 0, 1, 2)  # the objects were not found as themselves
    assert outcomes(detections, frame) == [FALSE_POSITIVE] * 3
    assert outcomes(detections, frame, rules=hard, class_agnostic=True) == [TRUE_POSITIVE, TRUE_POSITIVE,
                                                                           FALSE_POSITIVE]


def test_a_neutral_object_takes_one_detection_and_dontcare_takes_any_number():
    easy = kitti_rules("easy")
    tall = [0, 0, 40, 45]
    frame = truth([tall, [100, 0, 300, 100]], ["car", "dontcare"], ignore=[False, True], occlusion=[2, math.nan],
                  source=["Car", "DontCare"])
    detections = boxes([tall, tall, [110, 10, 130, 60], [150, 10, 200, 60]], [0.9, 0.8, 0.7, 0.6], ["car"] * 4)
    # the largely occluded car is outside "easy": its first detection is neutral, a duplicate a false
    # positive (as in the devkit); detections wholly inside DontCare are ignored however small their IoU
    assert outcomes(detections, frame, rules=easy) == [IGNORED, FALSE_POSITIVE, IGNORED, IGNORED]
    assert outcomes(detections, frame) == [TRUE_POSITIVE, FALSE_POSITIVE, IGNORED, IGNORED]


def test_unknown_difficulty_is_a_config_error():
    with pytest.raises(ConfigError, match="easy, moderate, hard"):
        kitti_rules("medium")


def test_importing_the_metrics_does_not_import_torch():
    code = "import sys, dqi.detectors.metrics; assert 'torch' not in sys.modules, 'torch imported'"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


# ---------------------------------------------------------------- per-frame AP against pycocotools

CLASSES = ("car", "pedestrian", "cyclist")


def random_frame(rng: np.random.Generator) -> tuple[Boxes, GroundTruth]:
    """Objects (a few of them crowd regions) and detections: jittered copies, strays, wrong classes, ties."""
    n_gt = int(rng.integers(1, 9))
    xy = rng.uniform(0, 300, (n_gt, 2))
    gt_xyxy = np.concatenate([xy, xy + rng.uniform(8, 90, (n_gt, 2))], axis=1).astype(np.float32)
    gt_labels = tuple(rng.choice(CLASSES, n_gt))
    crowd = rng.uniform(size=n_gt) < 0.2
    crowd[rng.integers(0, n_gt)] |= rng.uniform() < 0.3
    picks = rng.integers(0, n_gt, int(rng.integers(0, 14)))
    copies = gt_xyxy[picks] + rng.normal(0, rng.uniform(1, 12), (len(picks), 4))
    strays = rng.uniform(0, 300, (int(rng.integers(0, 5)), 2))
    strays = np.concatenate([strays, strays + rng.uniform(5, 60, strays.shape)], axis=1)
    det_xyxy = np.concatenate([copies, strays]).reshape(-1, 4)
    det_xyxy = np.concatenate([np.minimum(det_xyxy[:, :2], det_xyxy[:, 2:]),
                               np.maximum(det_xyxy[:, :2], det_xyxy[:, 2:])], axis=1).astype(np.float32)
    det_labels = [gt_labels[p] if rng.uniform() < 0.8 else str(rng.choice(CLASSES)) for p in picks]
    det_labels += list(rng.choice(CLASSES, len(strays)))
    scores = rng.uniform(0.01, 1.0, len(det_xyxy))
    if rng.uniform() < 0.3:
        scores = scores.round(1).clip(0.1, 1.0)  # ties: both sides keep the input order (stable sorts)
    return (Boxes(det_xyxy, scores.astype(np.float32), tuple(det_labels)),
            GroundTruth(gt_xyxy, gt_labels, ignore=crowd))


def pycocotools_ap(detections: Boxes, ground_truth: GroundTruth, class_agnostic: bool) -> float:
    """COCOeval on this one image at IoU 0.5, area 'all', 100 detections; -1 where pycocotools has no value."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    ids = {name: i + 1 for i, name in enumerate(CLASSES)}

    def xywh(box) -> list[float]:
        x1, y1, x2, y2 = (float(v) for v in box)
        return [x1, y1, x2 - x1, y2 - y1]

    annotations = [{"id": i + 1, "image_id": 1, "category_id": ids[label], "bbox": xywh(box),
                    "area": xywh(box)[2] * xywh(box)[3], "iscrowd": int(crowd)}
                   for i, (box, label, crowd) in enumerate(zip(ground_truth.xyxy, ground_truth.labels,
                                                              ground_truth.ignore))]
    dataset = {"images": [{"id": 1, "width": 400, "height": 400}], "annotations": annotations,
               "categories": [{"id": i, "name": name} for name, i in ids.items()]}
    results = [{"image_id": 1, "category_id": ids[label], "bbox": xywh(box), "score": float(score)}
               for box, label, score in zip(detections.xyxy, detections.labels, detections.scores)]
    with contextlib.redirect_stdout(io.StringIO()):  # COCOeval reports its progress on stdout
        coco = COCO()
        coco.dataset = dataset
        coco.createIndex()
        if results:
            found = coco.loadRes(results)
        else:  # loadRes cannot take an empty list
            found = COCO()
            found.dataset = {**dataset, "annotations": []}
            found.createIndex()
        evaluation = COCOeval(coco, found, "bbox")
        evaluation.params.imgIds = [1]
        evaluation.params.iouThrs = np.array([0.5])
        evaluation.params.useCats = 0 if class_agnostic else 1
        evaluation.evaluate()
        evaluation.accumulate()
    precision = evaluation.eval["precision"][0, :, :, 0, -1]  # (101 recall points, classes), area all, 100 dets
    valid = precision[precision > -1]
    return float(valid.mean()) if valid.size else -1.0


@pytest.mark.parametrize("class_agnostic", [False, True])
def test_per_frame_ap_equals_pycocotools(class_agnostic):
    pytest.importorskip("pycocotools")
    rng = np.random.default_rng(17 + class_agnostic)
    differences, references, with_crowd = [], [], 0
    for _ in range(150):
        detections, ground_truth = random_frame(rng)
        if class_agnostic:
            # Without classes COCOeval lists detections class by class before its stable sort by score, so
            # equal scores rank by category; ours keep the order given (docs/labels.md): give that order.
            order = sorted(range(len(detections)), key=lambda i: CLASSES.index(detections.labels[i]))
            detections = Boxes(detections.xyxy[order], detections.scores[order],
                               tuple(detections.labels[i] for i in order))
        matching = match_detections(detections, ground_truth, class_agnostic=class_agnostic)
        ours = detection_stats(detections, ground_truth, class_agnostic=class_agnostic, matching=matching).ap50
        reference = pycocotools_ap(detections, ground_truth, class_agnostic)
        if reference == -1.0:  # only crowd regions: pycocotools has no AP; ours is 1.0 / 0.0 (docs/labels.md)
            assert ours == (1.0 if (matching.outcome != IGNORED).sum() == 0 else 0.0)
            continue
        differences.append(abs(ours - reference))
        references.append(reference)
        with_crowd += bool(ground_truth.ignore.any() and (matching.outcome == IGNORED).any())
    # the frames exercise the crowd rule and APs strictly between 0 and 1, not only the easy ends
    assert len(references) >= 120 and with_crowd >= 20 and sum(0 < r < 1 for r in references) >= 50
    assert max(differences) <= 1e-6, max(differences)


def test_error_kinds_of_a_frame_worked_by_hand():
    """One false positive of each kind, one ignored detection and one missed object."""
    from dqi.datasets.classmap import DONTCARE
    from dqi.detectors.metrics import ERROR_KINDS, error_kinds

    truth = GroundTruth(np.float32([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10], [60, 0, 70, 10],
                                    [100, 0, 140, 40]]),
                        ["car", "car", "pedestrian", "car", DONTCARE], np.array([0, 0, 0, 0, 1], bool))
    dets = Boxes(np.float32([[0, 0, 10, 10],      # TP on object 0
                             [0, 0, 10, 9],       # same class, IoU 0.9 with the taken object 0: duplicate
                             [20, 0, 30, 10],     # van on the car 1: class
                             [40, 0, 46, 10],     # pedestrian, IoU 0.6: TP on object 2
                             [40, 0, 44, 10],     # pedestrian, IoU 0.4 with object 2 (taken): localisation
                             [26, 0, 36, 10],     # pedestrian, IoU 0.25 with car 1, 0 with object 2: both
                             [80, 0, 90, 10],     # nothing near: background
                             [105, 5, 115, 15]]), # inside the DontCare region: ignored
                 np.float32([0.9, 0.8, 0.85, 0.7, 0.6, 0.5, 0.4, 0.3]),
                 ["car", "car", "van", "pedestrian", "pedestrian", "pedestrian", "car", "car"])
    matching = match_detections(dets, truth)
    assert list(matching.outcome) == [1, 0, 0, 1, 0, 0, 0, 2]
    kinds = error_kinds(dets, truth, matching)
    assert list(kinds) == list(ERROR_KINDS)
    # object 1 (car) and object 3 (car) are missed: the van does not find the car
    assert kinds == {"duplicate": 1, "class": 1, "localisation": 1, "both": 1, "background": 1, "missed": 2}
    assert sum(v for k, v in kinds.items() if k != "missed") == int(matching.fp.sum())
    none = match_detections(Boxes.empty(), truth)
    assert error_kinds(Boxes.empty(), truth, none) == {**dict.fromkeys(ERROR_KINDS, 0), "missed": 4}
