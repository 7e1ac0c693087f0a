"""The DQI of one frame (paper eq. 1), counting the detections that match the ground truth.

    DQI = mean over the H x W pixels of (S + O)
    S   = 255 * fine_grained(image)                                 (whole frame, native resolution)
    O[y1:y2, x1:x2] += c_i * 255 * fine_grained(image[y1:y2, x1:x2])  for each counted detection i

Counted detections (mode "tp", the paper's): the true positives of `dqi.detectors.metrics.match_detections`
(greedy by score, IoU >= `iou` with an unmatched object of the detection's class; detections on ignore
regions, neutral objects of `rules` and neighbouring classes are neither counted nor false positives).
Mode "all" counts every detection and needs no ground truth. The frame's detection statistics
(precision, recall, F1, AP by pycocotools' per-image rule) are `dqi.detectors.metrics.detection_stats`;
their edge cases are in docs/labels.md.
"""

from __future__ import annotations

import math

import numpy as np

from dqi._util.images import check_image
from dqi.detectors.metrics import (
    FALSE_POSITIVE,
    IGNORED,
    TRUE_POSITIVE,
    Matching,
    MatchRules,
    check_boxes,
    check_iou,
    detection_stats,
    match_detections,
)
from dqi.errors import ConfigError
from dqi.quality.saliency import fine_grained
from dqi.types import Boxes, DQIRecord, GroundTruth

# The matching lives in dqi.detectors.metrics; these names stay importable from here.
__all__ = ["FALSE_POSITIVE", "IGNORED", "MODES", "TRUE_POSITIVE", "Matching", "MatchRules", "compute_dqi",
           "counted_detections", "detection_stats", "integer_box", "match_detections", "object_map"]

MODES = ("tp", "all")


def integer_box(box: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """Pixel box of a float xyxy box: floor of the clipped top-left, ceil of the clipped bottom-right.

    The result may be empty (x2 <= x1 or y2 <= y1) for boxes outside the image.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    return (math.floor(max(0.0, x1)), math.floor(max(0.0, y1)),
            math.ceil(min(float(width), x2)), math.ceil(min(float(height), y2)))


def counted_detections(detections: Boxes, ground_truth: GroundTruth | None, *, mode: str = "tp", iou: float = 0.5,
                       class_agnostic: bool = False, rules: MatchRules | None = None
                       ) -> tuple[np.ndarray, Matching | None]:
    """Which detections enter O: (N,) bool mask, and the matching (None without ground truth)."""
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    check_boxes(detections, "detections")
    if ground_truth is None:
        if mode == "tp":
            raise ConfigError("mode 'tp' needs ground truth; use mode 'all' to count every detection")
        return np.ones(len(detections), bool), None
    matching = match_detections(detections, ground_truth, iou=iou, class_agnostic=class_agnostic, rules=rules)
    counted = matching.tp if mode == "tp" else np.ones(len(detections), bool)
    return counted, matching


def object_map(image: np.ndarray, detections: Boxes, counted: np.ndarray | None = None) -> np.ndarray:
    """O of eq. 1 as a float32 (H, W) map on the [0, 255 * sum(c_i)] scale (for plots; DQI does not need it)."""
    image = check_image(image, channels=(1, 3, 4), what="compute_dqi image")
    height, width = image.shape[:2]
    o_map = np.zeros((height, width), np.float64)
    counted = np.ones(len(detections), bool) if counted is None else np.asarray(counted, bool)
    for box, score in zip(detections.xyxy[counted], detections.scores[counted]):
        x1, y1, x2, y2 = integer_box(box, width, height)
        if x2 > x1 and y2 > y1:
            o_map[y1:y2, x1:x2] += float(score) * 255.0 * fine_grained(image[y1:y2, x1:x2])
    return o_map.astype(np.float32)


def compute_dqi(image: np.ndarray, detections: Boxes, ground_truth: GroundTruth | None, *, mode: str = "tp",
                iou: float = 0.5, class_agnostic: bool = False, rules: MatchRules | None = None,
                threads: int | None = None) -> DQIRecord:
    """DQI of one frame (paper eq. 1) with both of its terms and the frame's detection statistics.

    Args:
        image: BGR uint8 (H, W, 3) as `cv2.imread` returns it (gray (H, W) works too).
        detections: the detector's boxes after its thresholds, xyxy pixels, scores in [0, 1].
        ground_truth: the frame's annotations; required in mode "tp", optional in mode "all".
        mode: "tp" counts the true positives only (the paper's), "all" every detection.
        iou: IoU threshold of a true positive and of an ignore-region match.
        class_agnostic: match across classes.
        rules: a dataset toolkit's evaluation rules (`dqi.detectors.metrics.kitti_rules("moderate")`); None
            (the paper's): every annotated object counts.
        threads: threads of the saliency map (`dqi.quality.saliency.fine_grained`); pass 1 inside a process pool.

    Returns:
        DQIRecord on the [0, 255] saliency scale; `stats` is None in mode "all" without ground truth.
    """
    image = check_image(image, channels=(1, 3, 4), what="compute_dqi image")
    iou = check_iou(iou)
    counted, matching = counted_detections(detections, ground_truth, mode=mode, iou=iou,
                                           class_agnostic=class_agnostic, rules=rules)
    height, width = image.shape[:2]
    saliency_term = 255.0 * float(fine_grained(image, threads=threads).mean(dtype=np.float64))
    # mean(O) = sum_i c_i * 255 * sum(crop saliency_i) / (H W): the same as adding into O, without the map.
    object_sum = 0.0
    n_counted = 0
    for box, score in zip(detections.xyxy[counted], detections.scores[counted]):
        x1, y1, x2, y2 = integer_box(box, width, height)
        if x2 <= x1 or y2 <= y1:
            continue
        crop = fine_grained(image[y1:y2, x1:x2], threads=threads)
        object_sum += float(score) * 255.0 * float(crop.sum(dtype=np.float64))
        n_counted += 1
    object_term = object_sum / (height * width)
    stats = None
    if ground_truth is not None:
        stats = detection_stats(detections, ground_truth, iou=iou, class_agnostic=class_agnostic, rules=rules,
                                matching=matching)
    return DQIRecord(dqi=saliency_term + object_term, saliency_term=saliency_term, object_term=object_term,
                     n_counted=n_counted, stats=stats)
