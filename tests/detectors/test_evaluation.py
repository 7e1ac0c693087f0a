"""Dataset-level AP@0.5 (VOC all-point) against hand-worked cases and a plain re-implementation."""

from __future__ import annotations

import numpy as np
import pytest

from dqi.detectors.default.evaluation import voc_ap, voc_map
from dqi.detectors.metrics import box_iou
from dqi.types import Boxes, GroundTruth


def _gt(boxes, labels, ignore=None):
    return GroundTruth(np.array(boxes, np.float32).reshape(-1, 4), labels, ignore=ignore)


def _det(boxes, scores, labels):
    return Boxes(np.array(boxes, np.float32).reshape(-1, 4), np.array(scores, np.float32), labels)


def test_box_iou_matches_a_hand_computed_value():
    assert box_iou([[0, 0, 10, 10]], [[5, 0, 15, 10]])[0, 0] == pytest.approx(50 / 150)
    assert box_iou([[0, 0, 10, 10]], [[20, 20, 30, 30]])[0, 0] == 0.0


def test_hand_worked_precision_recall_curve():
    # Two truths; detections by score: TP (0.9), FP (0.8), TP (0.7). Precision 1, 1/2, 2/3 at recall
    # 1/2, 1/2, 1. All-point AP = 1/2 * 1 + 1/2 * 2/3 = 5/6.
    truths = [_gt([[0, 0, 10, 10], [20, 0, 30, 10]], ("car", "car"))]
    dets = [_det([[0, 0, 10, 10], [50, 50, 60, 60], [20, 0, 30, 10]], [0.9, 0.8, 0.7], ("car", "car", "car"))]
    assert voc_ap(dets, truths)[0] == pytest.approx(5 / 6)
    # A duplicate of a matched truth is a false positive; a detection on an ignore region is neither.
    truths = [_gt([[0, 0, 10, 10], [40, 40, 60, 60]], ("car", "dontcare"), ignore=[False, True])]
    dets = [_det([[0, 0, 10, 10], [0, 0, 10, 10], [41, 41, 59, 59]], [0.9, 0.95, 0.99], ("car",) * 3)]
    # 0.99 lies on the ignore region (skipped), 0.95 is the TP, 0.9 the duplicate FP: precision 1 at recall 1.
    assert voc_ap(dets, truths) == (pytest.approx(1.0), 1)
    dets = [_det([[0, 0, 10, 10], [1, 0, 10, 10]], [0.9, 0.8], ("car", "car"))]
    assert voc_ap(dets, truths)[0] == pytest.approx(1.0), "a later duplicate cannot lower all-point AP"


def _plain_ap(dets, truths, label):
    """A straightforward VOC all-point AP (one class, no ignore regions), written independently."""
    scored = []
    n = 0
    for det, truth in zip(dets, truths):
        gt = [b for b, lab in zip(truth.xyxy, truth.labels) if lab == label]
        n += len(gt)
        used = [False] * len(gt)
        for i in sorted(range(len(det)), key=lambda i: -det.scores[i]):
            if det.labels[i] != label:
                continue
            best, best_iou = -1, 0.5
            for j, g in enumerate(gt):
                iou = box_iou(det.xyxy[i:i + 1], g[None])[0, 0]
                if not used[j] and iou >= best_iou:
                    best, best_iou = j, iou
            if best >= 0:
                used[best] = True
            scored.append((det.scores[i], best >= 0))
    scored.sort(key=lambda x: -x[0])
    tp = np.cumsum([s[1] for s in scored])
    precision = tp / np.arange(1, len(scored) + 1)
    recall = tp / n
    ap = 0.0
    for k in range(len(scored)):
        previous = recall[k - 1] if k else 0.0
        ap += (recall[k] - previous) * precision[k:].max()
    return ap


def test_random_cases_match_a_plain_implementation():
    rng = np.random.default_rng(0)
    dets, truths = [], []
    for _ in range(12):
        n = int(rng.integers(1, 6))
        xy = rng.uniform(0, 200, (n, 2))
        gt = np.concatenate([xy, xy + rng.uniform(10, 60, (n, 2))], axis=1)
        labels = tuple(rng.choice(["car", "pedestrian"], n))
        truths.append(_gt(gt, labels))
        k = int(rng.integers(0, 8))
        picks = rng.integers(0, n, k)
        boxes = gt[picks] + rng.normal(0, 6, (k, 4))
        det_labels = tuple(labels[p] if rng.random() < 0.8 else "car" for p in picks)
        dets.append(_det(boxes, rng.random(k), det_labels))
    result = voc_map(dets, truths)
    for label in ("car", "pedestrian"):
        assert result[label] == pytest.approx(_plain_ap(dets, truths, label), abs=1e-9)
    assert result["mAP"] == pytest.approx((result["car"] + result["pedestrian"]) / 2)
