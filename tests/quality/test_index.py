"""compute_dqi against a deliberately plain implementation, and the matching rules case by case."""

from __future__ import annotations

import math

import numpy as np
import pytest

import dqi
from dqi.detectors.metrics import ap_coco101, box_iou
from dqi.errors import ConfigError, DataError
from dqi.quality.index import (
    FALSE_POSITIVE,
    IGNORED,
    TRUE_POSITIVE,
    compute_dqi,
    detection_stats,
    match_detections,
    object_map,
)
from dqi.quality.saliency import fine_grained
from dqi.types import Boxes, GroundTruth

# ---------------------------------------------------------------- the plain reference, written from the issue text


def plain_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def plain_ioa(a, b) -> float:
    """Intersection over the area of `a` (a detection's share inside an ignore region)."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    area = (a[2] - a[0]) * (a[3] - a[1])
    return ix * iy / area if area > 0 else 0.0


def plain_match(det_boxes, det_scores, det_labels, gt_boxes, gt_labels, gt_ignore, thr, agnostic):
    """Greedy by score, one detection at a time, Python lists only. Returns outcome per detection."""
    order = sorted(range(len(det_scores)), key=lambda i: -det_scores[i])  # sorted() is stable
    taken = [False] * len(gt_boxes)
    outcome = ["fp"] * len(det_scores)
    for d in order:
        best, best_g = -1.0, None
        for g in range(len(gt_boxes)):
            if gt_ignore[g] or taken[g] or (not agnostic and gt_labels[g] != det_labels[d]):
                continue
            value = plain_iou(det_boxes[d], gt_boxes[g])
            if value > best:
                best, best_g = value, g
        if best_g is not None and best >= thr:
            taken[best_g] = True
            outcome[d] = "tp"
            continue
        if any(gt_ignore[g] and (agnostic or gt_labels[g] in (det_labels[d], "dontcare"))
               and plain_ioa(det_boxes[d], gt_boxes[g]) >= thr for g in range(len(gt_boxes))):
            outcome[d] = "ignored"
    return outcome


def plain_ap(scores, is_tp, n_gt) -> float:
    """COCO's 101-point rule, spelled out with loops."""
    if n_gt == 0:
        return 1.0 if not scores else 0.0
    if not scores:
        return 0.0
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    precisions, recalls, tp, fp = [], [], 0, 0
    for i in order:
        tp += is_tp[i]
        fp += not is_tp[i]
        precisions.append(tp / (tp + fp))
        recalls.append(tp / n_gt)
    total = 0.0
    for k in range(101):
        r = k / 100
        # interpolated precision: the best precision at any recall >= r
        candidates = [p for p, rec in zip(precisions, recalls) if rec >= r - 1e-12]
        total += max(candidates) if candidates else 0.0
    return total / 101


def plain_dqi(image, det_boxes, det_scores, counted):
    """Eq. 1 with explicit per-pixel loops over S + O."""
    height, width = image.shape[:2]
    s_map = 255.0 * fine_grained(image).astype(np.float64)
    o_map = [[0.0] * width for _ in range(height)]
    n_counted = 0
    for box, score, keep in zip(det_boxes, det_scores, counted):
        if not keep:
            continue
        x1 = math.floor(max(0.0, box[0]))
        y1 = math.floor(max(0.0, box[1]))
        x2 = math.ceil(min(width, box[2]))
        y2 = math.ceil(min(height, box[3]))
        if x2 <= x1 or y2 <= y1:
            continue
        n_counted += 1
        crop = fine_grained(np.ascontiguousarray(image[y1:y2, x1:x2]))
        for y in range(y1, y2):
            for x in range(x1, x2):
                o_map[y][x] += score * 255.0 * float(crop[y - y1, x - x1])
    total_s = total_o = 0.0
    for y in range(height):
        for x in range(width):
            total_s += s_map[y, x]
            total_o += o_map[y][x]
    n = height * width
    return (total_s + total_o) / n, total_s / n, total_o / n, n_counted


# ---------------------------------------------------------------- helpers

def scene(rng, height, width):
    """A small image of a gradient, two rectangles and noise."""
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([(x * 255 // max(1, width - 1)), (y * 255 // max(1, height - 1)),
                      np.full_like(x, 90)], axis=-1).astype(np.uint8)
    for _ in range(2):
        x1, y1 = rng.integers(0, width - 4), rng.integers(0, height - 4)
        image[y1:y1 + rng.integers(3, 10), x1:x1 + rng.integers(3, 12)] = rng.integers(0, 256, 3)
    noise = rng.integers(-20, 21, image.shape)
    return np.clip(image.astype(int) + noise, 0, 255).astype(np.uint8)


def random_boxes(rng, n, height, width, labels=("car", "pedestrian")):
    x1 = rng.uniform(-8, width, n)
    y1 = rng.uniform(-8, height, n)
    xyxy = np.stack([x1, y1, x1 + rng.uniform(0, width / 2, n), y1 + rng.uniform(0, height / 2, n)], axis=1)
    return xyxy.astype(np.float32), [labels[i] for i in rng.integers(0, len(labels), n)]


def boxes(xyxy, scores, labels=None) -> Boxes:
    labels = labels or ["car"] * len(scores)
    return Boxes(np.array(xyxy, np.float32).reshape(-1, 4), np.array(scores, np.float32), tuple(labels))


def gt(xyxy, labels=None, ignore=None) -> GroundTruth:
    n = len(xyxy)
    return GroundTruth(np.array(xyxy, np.float32).reshape(-1, 4), tuple(labels or ["car"] * n),
                       ignore=None if ignore is None else np.array(ignore, bool))


# ---------------------------------------------------------------- compute_dqi against the plain implementation

@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("mode", ["tp", "all"])
def test_compute_dqi_matches_plain_implementation(seed, mode):
    rng = np.random.default_rng(seed)
    height, width = int(rng.integers(12, 40)), int(rng.integers(12, 48))
    image = scene(rng, height, width)
    det_xyxy, det_labels = random_boxes(rng, int(rng.integers(0, 9)), height, width)
    gt_xyxy, gt_labels = random_boxes(rng, int(rng.integers(0, 6)), height, width)
    # make some detections true positives: jitter copies of ground-truth boxes
    copies = gt_xyxy[: len(gt_xyxy) // 2 + 1] + rng.uniform(-1.5, 1.5, (min(len(gt_xyxy), len(gt_xyxy) // 2 + 1), 4))
    det_xyxy = np.concatenate([det_xyxy, np.maximum(copies, copies[:, [0, 1, 0, 1]])]).astype(np.float32)
    det_labels = det_labels + gt_labels[: len(copies)]
    scores = rng.uniform(0.05, 1.0, len(det_xyxy)).round(1).astype(np.float32)  # rounded: ties happen
    ignore = rng.uniform(size=len(gt_xyxy)) < 0.25
    gt_labels = [("dontcare" if rng.uniform() < 0.5 else label) if flag else label
                 for label, flag in zip(gt_labels, ignore)]
    detections = Boxes(det_xyxy, scores, tuple(det_labels))
    truth = GroundTruth(gt_xyxy, tuple(gt_labels), ignore=ignore)

    record = compute_dqi(image, detections, truth, mode=mode)

    outcome = plain_match(det_xyxy.tolist(), scores.tolist(), det_labels, gt_xyxy.tolist(), gt_labels,
                          ignore.tolist(), 0.5, False)
    counted = [o == "tp" for o in outcome] if mode == "tp" else [True] * len(outcome)
    want_dqi, want_s, want_o, want_n = plain_dqi(image, det_xyxy.tolist(), scores.tolist(), counted)
    assert record.dqi == pytest.approx(want_dqi, rel=1e-9, abs=1e-9)
    assert record.saliency_term == pytest.approx(want_s, rel=1e-9, abs=1e-9)
    assert record.object_term == pytest.approx(want_o, rel=1e-9, abs=1e-9)
    assert record.n_counted == want_n
    n_gt = int((~ignore).sum())
    tp = outcome.count("tp")
    fp = outcome.count("fp")
    stats = record.stats
    assert (stats.n_gt, stats.n_det, stats.tp, stats.fp, stats.fn) == (n_gt, len(scores), tp, fp, n_gt - tp)
    kept = [i for i, o in enumerate(outcome) if o != "ignored"]
    # class-aware AP: the mean over the frame's classes of each class's AP (pycocotools' per-image rule)
    classes = sorted({label for label, flag in zip(gt_labels, ignore) if not flag})
    per_class = [plain_ap([float(scores[i]) for i in kept if det_labels[i] == c],
                          [outcome[i] == "tp" for i in kept if det_labels[i] == c],
                          sum(label == c and not flag for label, flag in zip(gt_labels, ignore))) for c in classes]
    want_ap = (sum(per_class) / len(per_class) if classes
               else plain_ap([float(scores[i]) for i in kept], [outcome[i] == "tp" for i in kept], 0))
    assert stats.ap50 == pytest.approx(want_ap, abs=1e-12)


def test_object_map_mean_is_object_term():
    rng = np.random.default_rng(3)
    image = scene(rng, 30, 40)
    detections = boxes([[2.5, 3.2, 20.1, 18.9], [10, 10, 39.5, 29.9], [-5, -5, 4, 4]], [0.9, 0.4, 0.7])
    record = compute_dqi(image, detections, None, mode="all")
    o_map = object_map(image, detections)
    assert o_map.shape == (30, 40)
    assert float(o_map.astype(np.float64).mean()) == pytest.approx(record.object_term, rel=1e-6)
    assert record.n_counted == 3
    assert record.stats is None


def test_reexport_and_gray_image_and_no_detections():
    rng = np.random.default_rng(4)
    image = scene(rng, 20, 20)
    record = dqi.compute_dqi(image, Boxes.empty(), GroundTruth.empty())
    assert record.object_term == 0.0 and record.n_counted == 0
    assert record.dqi == pytest.approx(255.0 * fine_grained(image).astype(np.float64).mean(), rel=1e-12)
    gray = image[:, :, 0].copy()
    assert compute_dqi(gray, Boxes.empty(), None, mode="all").dqi == pytest.approx(
        255.0 * fine_grained(gray).astype(np.float64).mean(), rel=1e-12)


def test_boxes_outside_or_empty_are_skipped_and_partial_ones_clipped():
    rng = np.random.default_rng(5)
    image = scene(rng, 16, 24)
    detections = boxes([[30, 2, 40, 10],      # wholly right of the image
                        [5, 5, 5, 9],         # zero width
                        [5.2, 5.2, 5.3, 5.3],  # sub-pixel: floor/ceil make it 1x1
                        [-3.7, -2.2, 7.5, 30.0]], [1.0, 1.0, 0.5, 0.25])
    record = compute_dqi(image, detections, None, mode="all")
    assert record.n_counted == 2
    crop = 255.0 * fine_grained(np.ascontiguousarray(image[0:16, 0:8])).astype(np.float64)
    pixel = 255.0 * fine_grained(np.ascontiguousarray(image[5:6, 5:6])).astype(np.float64)
    assert record.object_term == pytest.approx((0.25 * crop.sum() + 0.5 * pixel.sum()) / (16 * 24), rel=1e-9)


# ---------------------------------------------------------------- matching, case by case

def outcomes(detections, truth, **kwargs):
    return match_detections(detections, truth, **kwargs).outcome.tolist()


def test_score_order_decides_who_takes_a_ground_truth():
    truth = gt([[0, 0, 10, 10]])
    # the lower-scored detection overlaps better, but the higher-scored one goes first
    detections = boxes([[0, 0, 10, 10], [0, 0, 10, 8]], [0.3, 0.9])
    assert outcomes(detections, truth) == [FALSE_POSITIVE, TRUE_POSITIVE]


def test_equal_scores_keep_input_order():
    truth = gt([[0, 0, 10, 10]])
    detections = boxes([[0, 0, 10, 8], [0, 0, 10, 10]], [0.5, 0.5])
    assert outcomes(detections, truth) == [TRUE_POSITIVE, FALSE_POSITIVE]


def test_equal_iou_takes_the_lower_ground_truth_index_and_a_taken_one_falls_back():
    truth = gt([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 6]])
    detections = boxes([[0, 0, 10, 10]] * 4, [0.9, 0.8, 0.7, 0.6])
    matching = match_detections(detections, truth)
    assert matching.gt_index.tolist() == [0, 1, 2, -1]
    assert matching.outcome.tolist() == [TRUE_POSITIVE] * 3 + [FALSE_POSITIVE]


def test_iou_threshold_is_inclusive_and_configurable():
    truth = gt([[0, 0, 10, 10]])
    detections = boxes([[0, 0, 10, 5]], [0.9])  # IoU exactly 0.5
    assert outcomes(detections, truth) == [TRUE_POSITIVE]
    assert outcomes(detections, truth, iou=0.51) == [FALSE_POSITIVE]


def test_ignore_regions_absorb_detections_but_never_a_true_positive():
    truth = gt([[0, 0, 10, 10], [20, 20, 40, 40]], labels=["car", "dontcare"], ignore=[False, True])
    detections = boxes([[0, 0, 10, 10],      # TP
                        [0, 0, 10, 10],      # duplicate, no ignore region near: FP
                        [21, 21, 40, 40],    # in the ignore region: ignored
                        [20, 20, 39, 39],    # a second one in the same region: ignored too
                        [60, 60, 70, 70]],   # nothing: FP
                       [0.9, 0.8, 0.7, 0.6, 0.5], ["car", "car", "car", "truck", "car"])
    assert outcomes(detections, truth) == [TRUE_POSITIVE, FALSE_POSITIVE, IGNORED, IGNORED, FALSE_POSITIVE]
    stats = detection_stats(detections, truth)
    assert (stats.n_gt, stats.n_det, stats.tp, stats.fp, stats.fn) == (1, 5, 1, 2, 0)
    assert stats.precision == pytest.approx(1 / 3)


def test_a_detection_on_both_a_ground_truth_and_an_ignore_region_is_a_true_positive():
    truth = gt([[20, 20, 40, 40], [0, 0, 10, 10]], ignore=[True, False])
    truth_overlap = gt([[0, 0, 10, 10], [0, 0, 10, 10]], ignore=[True, False])
    assert outcomes(boxes([[0, 0, 10, 10]], [0.9]), truth) == [TRUE_POSITIVE]
    assert outcomes(boxes([[0, 0, 10, 10]] * 2, [0.9, 0.8]), truth_overlap) == [TRUE_POSITIVE, IGNORED]


def test_an_ignore_region_with_a_class_takes_that_class_only():
    truth = gt([[0, 0, 10, 10]], labels=["pedestrian"], ignore=[True])  # a COCO crowd region
    detections = boxes([[0, 0, 10, 10]] * 2, [0.9, 0.8], ["pedestrian", "car"])
    assert outcomes(detections, truth) == [IGNORED, FALSE_POSITIVE]
    assert outcomes(detections, truth, class_agnostic=True) == [IGNORED, IGNORED]


def test_ignored_detections_are_not_counted_in_dqi():
    rng = np.random.default_rng(6)
    image = scene(rng, 20, 20)
    truth = gt([[0, 0, 20, 20]], ignore=[True])
    record = compute_dqi(image, boxes([[0, 0, 20, 20]], [0.9]), truth)
    assert record.n_counted == 0 and record.object_term == 0.0
    assert (record.stats.tp, record.stats.fp, record.stats.n_gt) == (0, 0, 0)
    assert record.stats.ap50 == 1.0  # nothing to find, nothing wrongly claimed


def test_classes_must_agree_unless_class_agnostic():
    truth = gt([[0, 0, 10, 10]], labels=["pedestrian"])
    detections = boxes([[0, 0, 10, 10]], [0.9], ["car"])
    assert outcomes(detections, truth) == [FALSE_POSITIVE]
    assert outcomes(detections, truth, class_agnostic=True) == [TRUE_POSITIVE]


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("agnostic", [False, True])
def test_crowded_scene_matches_plain_greedy(seed, agnostic):
    rng = np.random.default_rng(100 + seed)
    gt_xyxy, gt_labels = random_boxes(rng, 40, 60, 80, labels=("car", "pedestrian", "cyclist"))
    picks = rng.integers(0, 40, 60)
    det_xyxy = gt_xyxy[picks] + rng.normal(0, 2.0, (60, 4)).astype(np.float32)
    det_xyxy = np.concatenate([np.minimum(det_xyxy[:, :2], det_xyxy[:, 2:]), np.maximum(det_xyxy[:, :2],
                                                                                          det_xyxy[:, 2:])], 1)
    det_labels = [gt_labels[p] if rng.uniform() < 0.8 else "car" for p in picks]
    scores = rng.integers(1, 6, 60).astype(np.float32) / 5  # many ties
    ignore = rng.uniform(size=40) < 0.2
    gt_labels = [("dontcare" if k % 2 else label) if flag else label
                 for k, (label, flag) in enumerate(zip(gt_labels, ignore))]
    detections = Boxes(det_xyxy, scores, tuple(det_labels))
    truth = GroundTruth(gt_xyxy, tuple(gt_labels), ignore=ignore)
    names = {TRUE_POSITIVE: "tp", FALSE_POSITIVE: "fp", IGNORED: "ignored"}
    got = [names[o] for o in match_detections(detections, truth, class_agnostic=agnostic).outcome.tolist()]
    want = plain_match(det_xyxy.tolist(), scores.tolist(), det_labels, gt_xyxy.tolist(), gt_labels,
                       ignore.tolist(), 0.5, agnostic)
    assert got == want
    assert 0 < got.count("tp") < 60


def test_box_iou_against_plain():
    rng = np.random.default_rng(7)
    a, _ = random_boxes(rng, 12, 30, 30)
    b, _ = random_boxes(rng, 9, 30, 30)
    b[0] = b[0, [0, 1, 0, 1]]  # a zero-area box
    got = box_iou(a, b)
    want = [[plain_iou(x, y) for y in b.tolist()] for x in a.tolist()]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- AP and the statistics' edge cases

def test_ap_hand_computed():
    # ranked: TP (r=.5, p=1), FP (r=.5, p=.5), TP (r=1, p=2/3); envelope 1 up to r=.5, then 2/3
    ap = ap_coco101([0.9, 0.8, 0.7], [True, False, True], n_gt=2)
    assert ap == pytest.approx((51 * 1.0 + 50 * (2 / 3)) / 101, abs=1e-12)
    # one of three objects found, with the first detection: precision 1 up to recall 1/3 (34 points)
    assert ap_coco101([0.5], [True], n_gt=3) == pytest.approx(34 / 101, abs=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_ap_against_plain(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 15))
    scores = rng.integers(0, 10, n).astype(float) / 10
    is_tp = (rng.uniform(size=n) < 0.6).tolist()
    n_gt = sum(is_tp) + int(rng.integers(0, 4))
    assert ap_coco101(scores, is_tp, n_gt) == pytest.approx(plain_ap(scores.tolist(), is_tp, n_gt),
                                                                   abs=1e-12)


@pytest.mark.parametrize("det, truth, want", [
    # (precision, recall, f1, ap50)
    ([], [], (1.0, 1.0, 1.0, 1.0)),                                   # nothing to find, nothing claimed
    ([[0, 0, 5, 5]], [], (0.0, 1.0, 0.0, 0.0)),                       # only false positives
    ([], [[0, 0, 5, 5]], (1.0, 0.0, 0.0, 0.0)),                       # only misses
    ([[0, 0, 5, 5]], [[0, 0, 5, 5]], (1.0, 1.0, 1.0, 1.0)),
    ([[0, 0, 5, 5], [9, 9, 12, 12]], [[0, 0, 5, 5], [20, 20, 25, 25]], (0.5, 0.5, 0.5, 51 / 101)),
])
def test_stats_edge_cases(det, truth, want):
    stats = detection_stats(boxes(det, [0.9, 0.5][: len(det)]), gt(truth))
    assert (stats.precision, stats.recall, stats.f1) == pytest.approx(want[:3])
    assert stats.ap50 == pytest.approx(want[3], abs=1e-12)
    assert stats.fn == stats.n_gt - stats.tp


# ---------------------------------------------------------------- validation

def test_bad_inputs_raise_naming_the_value():
    image = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(DataError, match="nan"):
        compute_dqi(image, boxes([[0, 0, 5, 5]], [float("nan")]), None, mode="all")
    with pytest.raises(DataError, match="1.5"):
        compute_dqi(image, boxes([[0, 0, 5, 5]], [1.5]), None, mode="all")
    with pytest.raises(DataError, match="x2 < x1"):
        compute_dqi(image, boxes([[6, 0, 5, 5]], [0.5]), None, mode="all")
    with pytest.raises(DataError, match="non-finite"):
        compute_dqi(image, boxes([[0, 0, np.inf, 5]], [0.5]), None, mode="all")
    with pytest.raises(DataError, match="float32"):
        compute_dqi(image.astype(np.float32), Boxes.empty(), None, mode="all")
    with pytest.raises(DataError, match=r"\(10, 10, 2\)"):
        compute_dqi(np.zeros((10, 10, 2), np.uint8), Boxes.empty(), None, mode="all")
    with pytest.raises(DataError, match="empty"):
        compute_dqi(np.zeros((0, 10, 3), np.uint8), Boxes.empty(), None, mode="all")
    with pytest.raises(ConfigError, match="'best'"):
        compute_dqi(image, Boxes.empty(), None, mode="best")
    with pytest.raises(ConfigError, match="needs ground truth"):
        compute_dqi(image, Boxes.empty(), None)
    with pytest.raises(ConfigError, match="1.5"):
        compute_dqi(image, Boxes.empty(), GroundTruth.empty(), iou=1.5)
    with pytest.raises(ValueError, match="shape"):
        Boxes(np.zeros((2, 3), np.float32), np.zeros(2, np.float32), ("car", "car"))
    with pytest.raises(TypeError, match="Boxes"):
        compute_dqi(image, [[0, 0, 5, 5]], None, mode="all")
