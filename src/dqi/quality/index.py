"""The DQI of one frame (paper eq. 1) and the matching of detections to ground truth.

    DQI = mean over the H x W pixels of (S + O)
    S   = 255 * fine_grained(image)                                 (whole frame, native resolution)
    O[y1:y2, x1:x2] += c_i * 255 * fine_grained(image[y1:y2, x1:x2])  for each counted detection i

Counted detections (mode "tp", the paper's): detections in descending score order (stable for
ties) each take, among the still-unmatched non-ignore ground-truth boxes of their class, the one
with the highest IoU (ties: the lower index); IoU >= `iou` makes a true positive, which is counted.
A detection that is not a true positive but has IoU >= `iou` with an ignore region is neither
counted nor a false positive. Class-less ignore regions (label `dqi.datasets.classmap.DONTCARE`, KITTI's
`DontCare`) take detections of any class; ignore regions that keep a class (COCO crowd) take that
class only (any class when class-agnostic); an ignore region may absorb any number of detections.
Everything else is a false positive. Mode "all" counts every detection and needs no ground truth.

Edge cases of the per-frame statistics (ignore regions excluded from n_gt; `n_det` is every
detection given, so tp + fp <= n_det when some fall in ignore regions):
    precision = tp / (tp + fp), and 1.0 when there is no (non-ignored) detection: nothing wrongly claimed;
    recall    = tp / n_gt,      and 1.0 when there is no ground truth: nothing missed;
    f1        = 2 p r / (p + r), and 0.0 when p + r == 0;
    ap50      = 101-point interpolated AP (COCO's rule) at IoU `iou`; 1.0 with neither ground truth
                nor detections, 0.0 with detections but no ground truth, 0.0 with ground truth but
                no detections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dqi._util.images import check_image
from dqi.datasets.classmap import DONTCARE
from dqi.errors import ConfigError, DataError
from dqi.quality.saliency import fine_grained
from dqi.types import Boxes, DetectionStats, DQIRecord, GroundTruth

MODES = ("tp", "all")

# Detection outcomes in `Matching.outcome`.
FALSE_POSITIVE, TRUE_POSITIVE, IGNORED = 0, 1, 2


@dataclass(frozen=True)
class Matching:
    """Outcome of matching one frame's detections to its ground truth.

    Attributes:
        outcome: (N,) int8 per detection, in the detections' own order: FALSE_POSITIVE, TRUE_POSITIVE or IGNORED.
        gt_index: (N,) int64 index of the ground-truth box a true positive took, -1 otherwise.
        iou: (N,) float32 IoU with that box (true positives) or with the best ignore region (IGNORED), else 0.
        n_gt: ground-truth boxes that are not ignore regions.
    """

    outcome: np.ndarray
    gt_index: np.ndarray
    iou: np.ndarray
    n_gt: int

    @property
    def tp(self) -> np.ndarray:
        return self.outcome == TRUE_POSITIVE

    @property
    def fp(self) -> np.ndarray:
        return self.outcome == FALSE_POSITIVE


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of `a` (N, 4) with every box of `b` (M, 4), xyxy pixels: float64 (N, M).

    Zero-area boxes have IoU 0 with everything (never NaN).
    """
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    width = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    height = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(width, 0, None) * np.clip(height, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _check_iou(iou: float) -> float:
    iou = float(iou)
    if not 0.0 < iou <= 1.0:
        raise ConfigError(f"iou threshold must be in (0, 1], got {iou}")
    return iou


def _check_boxes(boxes: Boxes | GroundTruth, what: str) -> None:
    if not isinstance(boxes, (Boxes, GroundTruth)):
        raise TypeError(f"{what} must be dqi.types.{'Boxes' if what == 'detections' else 'GroundTruth'}, "
                        f"got {type(boxes).__name__}")
    xyxy = boxes.xyxy
    bad = ~np.isfinite(xyxy).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(f"{what} box {i} has a non-finite coordinate: {xyxy[i].tolist()}")
    bad = (xyxy[:, 2] < xyxy[:, 0]) | (xyxy[:, 3] < xyxy[:, 1])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(f"{what} box {i} has x2 < x1 or y2 < y1: {xyxy[i].tolist()}")
    if isinstance(boxes, Boxes):
        scores = boxes.scores
        bad = ~((scores >= 0) & (scores <= 1))  # also catches NaN
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(f"detection {i} has score {float(scores[i])}; scores must be in [0, 1]")


def match_detections(detections: Boxes, ground_truth: GroundTruth, *, iou: float = 0.5,
                     class_agnostic: bool = False) -> Matching:
    """Match detections to ground truth by the rule of the module docstring (greedy, by score)."""
    iou = _check_iou(iou)
    _check_boxes(detections, "detections")
    _check_boxes(ground_truth, "ground truth")
    n = len(detections)
    outcome = np.full(n, FALSE_POSITIVE, np.int8)
    gt_index = np.full(n, -1, np.int64)
    best_iou = np.zeros(n, np.float32)
    ignore = ground_truth.ignore
    regular = np.flatnonzero(~ignore)
    regions = np.flatnonzero(ignore)
    overlaps = box_iou(detections.xyxy, ground_truth.xyxy)  # (n_det, n_gt_all)
    if class_agnostic:
        same_class = np.ones((n, len(ground_truth)), bool)
    else:
        det_labels = np.array(detections.labels, dtype=object).reshape(-1, 1)
        gt_labels = np.array(ground_truth.labels, dtype=object).reshape(1, -1)
        same_class = det_labels == gt_labels
    gt_is_dontcare = np.array([label == DONTCARE for label in ground_truth.labels], bool)
    taken = np.zeros(len(ground_truth), bool)
    for d in np.argsort(-detections.scores, kind="stable"):
        candidates = regular[same_class[d, regular] & ~taken[regular]]
        if len(candidates):
            g = candidates[np.argmax(overlaps[d, candidates])]  # argmax: the lower index wins ties
            if overlaps[d, g] >= iou:
                taken[g] = True
                outcome[d], gt_index[d], best_iou[d] = TRUE_POSITIVE, g, overlaps[d, g]
                continue
        near = regions[same_class[d, regions] | gt_is_dontcare[regions]]
        if len(near):
            r = near[np.argmax(overlaps[d, near])]
            if overlaps[d, r] >= iou:
                outcome[d], best_iou[d] = IGNORED, overlaps[d, r]
    return Matching(outcome=outcome, gt_index=gt_index, iou=best_iou, n_gt=len(regular))


def average_precision(scores: np.ndarray, is_tp: np.ndarray, n_gt: int) -> float:
    """101-point interpolated AP (COCO's rule) of one frame's ranked detections.

    Args:
        scores: (N,) confidences of the detections that count for AP (ignored ones left out).
        is_tp: (N,) bool, True for true positives.
        n_gt: number of ground-truth objects (ignore regions excluded).

    Edge cases as in the module docstring: no ground truth gives 1.0 without detections, else 0.0.
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    is_tp = np.asarray(is_tp, bool).reshape(-1)
    if n_gt == 0:
        return 1.0 if len(scores) == 0 else 0.0
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp_cum = np.cumsum(is_tp[order])
    fp_cum = np.cumsum(~is_tp[order])
    recall = tp_cum / n_gt
    precision = tp_cum / (tp_cum + fp_cum)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # the precision envelope
    thresholds = np.linspace(0.0, 1.0, 101)
    index = np.searchsorted(recall, thresholds, side="left")
    sampled = np.where(index < len(recall), precision[np.minimum(index, len(recall) - 1)], 0.0)
    return float(sampled.mean())


def detection_stats(detections: Boxes, ground_truth: GroundTruth, *, iou: float = 0.5,
                    class_agnostic: bool = False, matching: Matching | None = None) -> DetectionStats:
    """Per-frame TP/FP/FN, precision, recall, F1 and AP (edge cases in the module docstring)."""
    if matching is None:
        matching = match_detections(detections, ground_truth, iou=iou, class_agnostic=class_agnostic)
    tp = int(matching.tp.sum())
    fp = int(matching.fp.sum())
    n_gt = matching.n_gt
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / n_gt if n_gt else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    kept = matching.outcome != IGNORED
    ap = average_precision(detections.scores[kept], matching.tp[kept], n_gt)
    return DetectionStats(n_gt=n_gt, n_det=len(detections), tp=tp, fp=fp, fn=n_gt - tp,
                          precision=precision, recall=recall, f1=f1, ap50=ap)


def integer_box(box: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """Pixel box of a float xyxy box: floor of the clipped top-left, ceil of the clipped bottom-right.

    The result may be empty (x2 <= x1 or y2 <= y1) for boxes outside the image.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    return (math.floor(max(0.0, x1)), math.floor(max(0.0, y1)),
            math.ceil(min(float(width), x2)), math.ceil(min(float(height), y2)))


def counted_detections(detections: Boxes, ground_truth: GroundTruth | None, *, mode: str = "tp", iou: float = 0.5,
                       class_agnostic: bool = False) -> tuple[np.ndarray, Matching | None]:
    """Which detections enter O: (N,) bool mask, and the matching (None without ground truth)."""
    if mode not in MODES:
        raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    _check_boxes(detections, "detections")
    if ground_truth is None:
        if mode == "tp":
            raise ConfigError("mode 'tp' needs ground truth; use mode 'all' to count every detection")
        return np.ones(len(detections), bool), None
    matching = match_detections(detections, ground_truth, iou=iou, class_agnostic=class_agnostic)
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
                iou: float = 0.5, class_agnostic: bool = False, threads: int | None = None) -> DQIRecord:
    """DQI of one frame (paper eq. 1) with both of its terms and the frame's detection statistics.

    Args:
        image: BGR uint8 (H, W, 3) as `cv2.imread` returns it (gray (H, W) works too).
        detections: the detector's boxes after its thresholds, xyxy pixels, scores in [0, 1].
        ground_truth: the frame's annotations; required in mode "tp", optional in mode "all".
        mode: "tp" counts the true positives only (the paper's), "all" every detection.
        iou: IoU threshold of a true positive and of an ignore-region match.
        class_agnostic: match across classes.
        threads: threads of the saliency map (`dqi.quality.saliency.fine_grained`); pass 1 inside a process pool.

    Returns:
        DQIRecord on the [0, 255] saliency scale; `stats` is None in mode "all" without ground truth.
    """
    image = check_image(image, channels=(1, 3, 4), what="compute_dqi image")
    iou = _check_iou(iou)
    counted, matching = counted_detections(detections, ground_truth, mode=mode, iou=iou,
                                           class_agnostic=class_agnostic)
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
        stats = detection_stats(detections, ground_truth, iou=iou, class_agnostic=class_agnostic, matching=matching)
    return DQIRecord(dqi=saliency_term + object_term, saliency_term=saliency_term, object_term=object_term,
                     n_counted=n_counted, stats=stats)
