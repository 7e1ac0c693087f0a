"""Detection metrics, once: IoU, the matching of detections to ground truth, per-frame statistics, AP by name.

Torch-free (numpy only), shared by `dqi.quality` (DQI counts the true positives), `dqi.studies` and the
detector evaluation. Two APs, never to be confused, each named for its rule:

    ap_coco101        101-point interpolated AP (pycocotools' COCOeval): the per-frame `ap50` and the studies
    ap_voc_all_point  all-point interpolated AP (Pascal VOC 2010+): the default detector's tables

Matching (`match_detections`): detections in descending score order (stable for ties) each take, among
the still-unmatched counted ground-truth objects of their class, the one with the highest IoU (ties: the
lower index); IoU >= `iou` makes a true positive. A detection that is not a true positive is IGNORED
(neither TP nor FP) when it overlaps an ignore region, by intersection over the detection's own area
>= `iou` (pycocotools' crowd rule, KITTI's DontCare rule); class-less regions (`DONTCARE`) take any class,
regions that keep a class (COCO/BDD100K crowd, BDD100K "other person") that class only (any class when
class-agnostic); a region absorbs any number of detections. Everything else is a false positive.

`MatchRules` (KITTI's difficulty levels, `kitti_rules`) add neutral objects: objects outside the level
(too low, too occluded, too truncated) or of a neutral type (Person_sitting) are matched like objects, one
detection each, but neither count as found nor as missed; a detection lower than the level's minimum
height is never TP or FP (if it takes a counted object, that object no longer counts); and a detection on
an object of a neighbouring class (car and van) is neither TP nor FP. docs/labels.md has the details.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dqi.datasets.classmap import DONTCARE
from dqi.errors import ConfigError, DataError
from dqi.types import Boxes, DetectionStats, GroundTruth

# Detection outcomes in `Matching.outcome`.
FALSE_POSITIVE, TRUE_POSITIVE, IGNORED = 0, 1, 2

# Version of the matching and per-frame statistics rules: label files and study journals record it, so
# rows computed under other rules are never mixed with these. 2: ignore regions by intersection over the
# detection's area; class-aware ap50 is the mean over the frame's classes (pycocotools' per-image AP).
STATS_VERSION = 2


# ------------------------------------------------------------------------------------------- overlaps

def _boxes64(boxes) -> np.ndarray:
    return np.asarray(boxes, np.float64).reshape(-1, 4)


def _intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    width = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    height = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    return np.clip(width, 0, None) * np.clip(height, 0, None)


def _area(a: np.ndarray) -> np.ndarray:
    return np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denominator > 0, numerator / np.where(denominator > 0, denominator, 1.0), 0.0)


def box_iou(a, b) -> np.ndarray:
    """IoU of every box of `a` (N, 4) with every box of `b` (M, 4), xyxy pixels: float64 (N, M).

    Zero-area boxes have IoU 0 with everything (never NaN).
    """
    a, b = _boxes64(a), _boxes64(b)
    inter = _intersection(a, b)
    return _ratio(inter, _area(a)[:, None] + _area(b)[None, :] - inter)


def box_ioa(a, b) -> np.ndarray:
    """Intersection of every box of `a` (N, 4) with every box of `b` (M, 4) over the area of the `a` box: (N, M).

    How much of a detection lies in an ignore region (pycocotools' IoU with a crowd box, KITTI's overlap
    with DontCare); 0 for a zero-area `a` box.
    """
    a, b = _boxes64(a), _boxes64(b)
    return _ratio(_intersection(a, b), _area(a)[:, None])


# ------------------------------------------------------------------------------------------- the two APs

def _ranked(scores, is_tp) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative TP and FP counts of detections ranked by score (descending, stable)."""
    scores = np.asarray(scores, np.float64).reshape(-1)
    is_tp = np.asarray(is_tp, bool).reshape(-1)
    order = np.argsort(-scores, kind="stable")
    return np.cumsum(is_tp[order]), np.cumsum(~is_tp[order])


def ap_coco101(scores, is_tp, n_gt: int) -> float:
    """101-point interpolated AP (pycocotools' COCOeval.accumulate) of ranked detections.

    Args:
        scores: (N,) confidences of the detections that count (ignored ones left out).
        is_tp: (N,) bool, True for true positives.
        n_gt: ground-truth objects that count.

    Returns:
        The mean over recall 0, 0.01, ..., 1 of the best precision at that recall or above (0 past the
        highest recall reached). Without ground truth: 1.0 without detections, else 0.0 (pycocotools has
        no value there).
    """
    tp, fp = _ranked(scores, is_tp)
    if n_gt == 0:
        return 1.0 if len(tp) == 0 else 0.0
    if len(tp) == 0:
        return 0.0
    recall = tp / n_gt
    precision = np.maximum.accumulate((tp / (tp + fp))[::-1])[::-1]  # the precision envelope
    index = np.searchsorted(recall, np.linspace(0.0, 1.0, 101), side="left")
    sampled = np.where(index < len(recall), precision[np.minimum(index, len(recall) - 1)], 0.0)
    return float(sampled.mean())


def ap_voc_all_point(scores, is_tp, n_gt: int) -> float:
    """All-point interpolated AP (Pascal VOC 2010+): the area under the precision envelope.

    Args as `ap_coco101`. Returns NaN without ground truth, 0.0 with ground truth but no detections.
    """
    tp, fp = _ranked(scores, is_tp)
    if n_gt == 0:
        return float("nan")
    if len(tp) == 0:
        return 0.0
    recall = np.concatenate([[0.0], tp / n_gt, [1.0]])
    precision = np.concatenate([[0.0], tp / (tp + fp), [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.flatnonzero(recall[1:] != recall[:-1])
    return float(np.sum((recall[steps + 1] - recall[steps]) * precision[steps + 1]))


# ------------------------------------------------------------------------------------------- matching rules

@dataclass(frozen=True)
class MatchRules:
    """Which objects and detections count, beyond ignore regions: a dataset toolkit's evaluation rules.

    Attributes:
        name: what settings and tables call these rules ("kitti-moderate").
        min_height: objects lower than this (pixels, y2 - y1) are neutral; detections lower than it are
            never TP or FP.
        max_occlusion: objects more occluded than this are neutral (NaN, unknown, passes).
        max_truncation: objects more truncated than this are neutral (NaN passes).
        neutral_types: source labels (`GroundTruth.source_labels`, lower case) of objects that are always
            neutral (KITTI's Person_sitting for a pedestrian detector).
        neighbours: pairs of vocabulary classes: a detection of one on an object of the other is neither
            TP nor FP (KITTI: car and van).
    """

    name: str
    min_height: float = 0.0
    max_occlusion: float = math.inf
    max_truncation: float = math.inf
    neutral_types: frozenset[str] = frozenset()
    neighbours: frozenset[tuple[str, str]] = frozenset()

    def neutral(self, truth: GroundTruth) -> np.ndarray:
        """(M,) bool: objects (not ignore regions) that these rules leave neutral."""
        height = truth.xyxy[:, 3].astype(np.float64) - truth.xyxy[:, 1]
        with np.errstate(invalid="ignore"):  # NaN occlusion/truncation compare False: the object passes
            outside = ((height < self.min_height) | (truth.occlusion > self.max_occlusion)
                       | (truth.truncation > self.max_truncation))
        typed = np.array([name.strip().lower() in self.neutral_types for name in truth.source_labels], bool)
        return (outside | typed.reshape(-1)) & ~truth.ignore

    def are_neighbours(self, detection_label: str, object_label: str) -> bool:
        return (detection_label, object_label) in self.neighbours or (object_label, detection_label) in self.neighbours


# KITTI object devkit (cpp/evaluate_object.cpp): MIN_HEIGHT, MAX_OCCLUSION, MAX_TRUNCATION per difficulty.
KITTI_DIFFICULTIES: dict[str, tuple[float, int, float]] = {
    "easy": (40.0, 0, 0.15), "moderate": (25.0, 1, 0.30), "hard": (25.0, 2, 0.50)}


def kitti_rules(difficulty: str) -> MatchRules:
    """KITTI's 2D evaluation at one difficulty: its level cuts, Person_sitting neutral, car and van neighbours."""
    if difficulty not in KITTI_DIFFICULTIES:
        raise ConfigError(f"KITTI difficulty must be one of {', '.join(KITTI_DIFFICULTIES)}, got {difficulty!r}")
    min_height, max_occlusion, max_truncation = KITTI_DIFFICULTIES[difficulty]
    return MatchRules(name=f"kitti-{difficulty}", min_height=min_height, max_occlusion=max_occlusion,
                      max_truncation=max_truncation, neutral_types=frozenset({"person_sitting"}),
                      neighbours=frozenset({("car", "van")}))


def add_kitti_difficulty_argument(parser) -> None:
    """`--kitti-difficulty`, the same on every command that matches detections to ground truth."""
    parser.add_argument("--kitti-difficulty", choices=tuple(KITTI_DIFFICULTIES), default=None,
                        help="match by KITTI's 2D evaluation at this level: objects below its height or beyond its "
                             "occlusion/truncation, and Person_sitting, are neither found nor missed; car and van "
                             "detections on each other's objects are neither TP nor FP (kitti: datasets only; "
                             "none: every object counts, as the paper's DQI)")


# ------------------------------------------------------------------------------------------- matching

@dataclass(frozen=True)
class Matching:
    """Outcome of matching one frame's detections to its ground truth.

    Attributes:
        outcome: (N,) int8 per detection, in the detections' own order: FALSE_POSITIVE, TRUE_POSITIVE or IGNORED.
        gt_index: (N,) int64 index of the ground-truth box a true positive took, -1 otherwise.
        iou: (N,) float32 IoU with that box (true positives), the overlap that made it IGNORED, else 0.
        counted: (M,) bool per ground-truth box: objects that count (found or missed); not ignore regions,
            not neutral objects.
    """

    outcome: np.ndarray
    gt_index: np.ndarray
    iou: np.ndarray
    counted: np.ndarray

    @property
    def n_gt(self) -> int:
        """Ground-truth objects that count."""
        return int(self.counted.sum())

    @property
    def tp(self) -> np.ndarray:
        return self.outcome == TRUE_POSITIVE

    @property
    def fp(self) -> np.ndarray:
        return self.outcome == FALSE_POSITIVE


def check_iou(iou: float) -> float:
    """The IoU threshold as a float in (0, 1], else ConfigError."""
    iou = float(iou)
    if not 0.0 < iou <= 1.0:
        raise ConfigError(f"iou threshold must be in (0, 1], got {iou}")
    return iou


def check_boxes(boxes: Boxes | GroundTruth, what: str) -> None:
    """DataError for a non-finite or inverted box, or a score outside [0, 1]."""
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


def _best(candidates: np.ndarray, overlap: np.ndarray, threshold: float) -> int:
    """Index of the candidate with the highest overlap (the lower index on ties) if it reaches `threshold`, else -1."""
    if not len(candidates):
        return -1
    g = candidates[np.argmax(overlap[candidates])]
    return int(g) if overlap[g] >= threshold else -1


def match_detections(detections: Boxes, ground_truth: GroundTruth, *, iou: float = 0.5,
                     class_agnostic: bool = False, rules: MatchRules | None = None) -> Matching:
    """Match detections to ground truth by the rule of the module docstring (greedy, by score)."""
    iou = check_iou(iou)
    check_boxes(detections, "detections")
    check_boxes(ground_truth, "ground truth")
    n, m = len(detections), len(ground_truth)
    outcome = np.full(n, FALSE_POSITIVE, np.int8)
    gt_index = np.full(n, -1, np.int64)
    best_overlap = np.zeros(n, np.float32)
    overlaps = box_iou(detections.xyxy, ground_truth.xyxy)  # (n, m)
    covered = box_ioa(detections.xyxy, ground_truth.xyxy)   # (n, m): share of each detection in each box
    det_labels = np.array(detections.labels, dtype=object).reshape(-1, 1)
    gt_labels = np.array(ground_truth.labels, dtype=object).reshape(1, -1)
    same_class = np.ones((n, m), bool) if class_agnostic else det_labels == gt_labels
    region = ground_truth.ignore
    takes_region = same_class | (gt_labels == DONTCARE)
    neutral = np.zeros(m, bool) if rules is None else rules.neutral(ground_truth)
    counted = ~region & ~neutral
    low = np.zeros(n, bool)
    neighbour = np.zeros((n, m), bool)
    if rules is not None:
        low = (detections.xyxy[:, 3].astype(np.float64) - detections.xyxy[:, 1]) < rules.min_height
        if rules.neighbours and not class_agnostic:
            neighbour = np.array([[rules.are_neighbours(d, g) for g in ground_truth.labels]
                                  for d in detections.labels], bool).reshape(n, m)
    taken = np.zeros(m, bool)
    for d in np.argsort(-detections.scores, kind="stable"):
        g = _best(np.flatnonzero(counted & same_class[d] & ~taken), overlaps[d], iou)
        if g >= 0:
            taken[g] = True
            best_overlap[d] = overlaps[d, g]
            if low[d]:  # KITTI: a too-low detection on an object makes the pair neutral
                outcome[d], counted[g] = IGNORED, False
            else:
                outcome[d], gt_index[d] = TRUE_POSITIVE, g
            continue
        g = _best(np.flatnonzero(neutral & same_class[d] & ~taken), overlaps[d], iou)
        if g >= 0:
            taken[g] = True
            outcome[d], best_overlap[d] = IGNORED, overlaps[d, g]
            continue
        if low[d]:
            outcome[d] = IGNORED
            continue
        g = _best(np.flatnonzero(~region & neighbour[d]), overlaps[d], iou)
        if g >= 0:
            outcome[d], best_overlap[d] = IGNORED, overlaps[d, g]
            continue
        g = _best(np.flatnonzero(region & takes_region[d]), covered[d], iou)
        if g >= 0:
            outcome[d], best_overlap[d] = IGNORED, covered[d, g]
    return Matching(outcome=outcome, gt_index=gt_index, iou=best_overlap, counted=counted)


# ------------------------------------------------------------------------------------------- per-frame statistics

def frame_ap(detections: Boxes, ground_truth: GroundTruth, matching: Matching, *,
             class_agnostic: bool = False) -> float:
    """Per-frame `ap_coco101` as pycocotools' COCOeval gives it for one image at one IoU.

    Class-agnostic: one ranking of every detection. Class-aware: the mean over the classes with counted
    ground truth in the frame of each class's AP (detections of other classes do not enter; pycocotools
    leaves a class without ground truth out). IGNORED detections are left out of every ranking. A frame
    without counted ground truth gives 1.0 without (non-ignored) detections, else 0.0.
    """
    kept = matching.outcome != IGNORED
    scores, is_tp = detections.scores, matching.tp
    classes = sorted({label for label, counts in zip(ground_truth.labels, matching.counted) if counts})
    if class_agnostic or not classes:
        return ap_coco101(scores[kept], is_tp[kept], matching.n_gt)
    det_labels = np.array(detections.labels, dtype=object)
    gt_labels = np.array(ground_truth.labels, dtype=object)
    aps = []
    for label in classes:
        mine = kept & (det_labels == label)
        aps.append(ap_coco101(scores[mine], is_tp[mine], int((matching.counted & (gt_labels == label)).sum())))
    return float(np.mean(aps))


def detection_stats(detections: Boxes, ground_truth: GroundTruth, *, iou: float = 0.5,
                    class_agnostic: bool = False, rules: MatchRules | None = None,
                    matching: Matching | None = None) -> DetectionStats:
    """Per-frame TP/FP/FN, precision, recall, F1 and AP (`frame_ap`).

    Edge cases (ignore regions and neutral objects excluded from n_gt; `n_det` is every detection given,
    so tp + fp <= n_det when some are IGNORED): precision = tp / (tp + fp), 1.0 when there is no counted
    detection; recall = tp / n_gt, 1.0 without ground truth; f1 = 2 p r / (p + r), 0.0 when p + r == 0.
    """
    if matching is None:
        matching = match_detections(detections, ground_truth, iou=iou, class_agnostic=class_agnostic, rules=rules)
    tp = int(matching.tp.sum())
    fp = int(matching.fp.sum())
    n_gt = matching.n_gt
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / n_gt if n_gt else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    ap = frame_ap(detections, ground_truth, matching, class_agnostic=class_agnostic)
    return DetectionStats(n_gt=n_gt, n_det=len(detections), tp=tp, fp=fp, fn=n_gt - tp,
                          precision=precision, recall=recall, f1=f1, ap50=ap)


def counted_per_class(ground_truth: GroundTruth, matching: Matching) -> dict[str, int]:
    """Counted ground-truth objects of each class (for APs pooled over frames)."""
    counts: dict[str, int] = {}
    for label, counts_here in zip(ground_truth.labels, matching.counted):
        if counts_here:
            counts[label] = counts.get(label, 0) + 1
    return counts


# ------------------------------------------------------------------------------------------- error kinds

ERROR_KINDS = ("duplicate", "class", "localisation", "both", "background", "missed")


def error_kinds(detections: Boxes, ground_truth: GroundTruth, matching: Matching, *, iou: float = 0.5,
                background_iou: float = 0.1) -> dict[str, int]:
    """Why a frame's false positives are false, and how many objects were missed: counts of ERROR_KINDS.

    The error types of TIDE (Bolya et al., ECCV 2020), counted rather than weighted by their AP cost. Each
    false positive of `matching` (class-aware, as `match_detections` gives it) takes the first kind that
    fits, against the counted objects (ignore regions and neutral objects take no part):
        duplicate     IoU >= `iou` with an object of its class (taken by a higher-scoring detection)
        class         IoU >= `iou` with an object of another class
        localisation  `background_iou` <= IoU < `iou` with an object of its class
        both          `background_iou` <= IoU < `iou` with an object of another class only
        background    IoU < `background_iou` with every object
    missed: counted objects no detection took.
    """
    iou, background_iou = check_iou(iou), check_iou(background_iou)
    counts = dict.fromkeys(ERROR_KINDS, 0)
    counted = matching.counted
    counts["missed"] = int(counted.sum()) - int(matching.tp.sum())
    false = np.flatnonzero(matching.outcome == FALSE_POSITIVE)
    if not len(false):
        return counts
    overlaps = box_iou(detections.xyxy[false], ground_truth.xyxy[counted])  # (fp, counted objects)
    det_labels = np.array(detections.labels, dtype=object)[false].reshape(-1, 1)
    gt_labels = np.array(ground_truth.labels, dtype=object)[counted].reshape(1, -1)
    same = det_labels == gt_labels
    best_same = np.where(same, overlaps, 0.0).max(axis=1, initial=0.0)
    best_other = np.where(~same, overlaps, 0.0).max(axis=1, initial=0.0)
    for own, other in zip(best_same, best_other):
        kind = ("duplicate" if own >= iou else "class" if other >= iou else "localisation" if own >= background_iou
                else "both" if other >= background_iou else "background")
        counts[kind] += 1
    return counts
