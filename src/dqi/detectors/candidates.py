"""Statistics of the candidates NMS suppressed, per frame (MetaDetect: Schubert, Kahl and Rottmann, IJCNN 2021).

A one-stage detector scores every location of every FPN level; NMS keeps the best of each cluster of
overlapping candidates and drops the rest. How many candidates a final box absorbed, how much their
scores, corners and sizes scatter and how well they overlap it say how sure the network was of that
object, which the final box alone does not. MetaDetect predicts from them whether each box is a true
positive; here they are aggregated per frame, for a flag of the frames the detector fails on.

    candidates = Candidates(xyxy, scores, classes, levels, level_max, level_counts)   # one image, pre-NMS
    values = candidate_statistics(candidates, final, nms_iou=0.5, class_agnostic=True)   # name -> float

Torch-free, numpy only. `dqi.detectors.default.runtime.DefaultOnnxDetector.detect_candidates` gives the
candidates of the default detector's own pass; `dqi detect --candidates FILE` writes the table.

Which final box a suppressed candidate belongs to: the highest-scoring final box it overlaps by IoU >
`nms_iou` (of its own class unless NMS was class-agnostic), which is the box that suppressed it in greedy
NMS. A candidate overlapping no final box by that much (its suppressor was later dropped by the
class-agnostic pass, the 100-box cap or the vocabulary) is an orphan, counted apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dqi.errors import DataError

__all__ = ["CANDIDATE_STATISTICS", "Candidates", "LEVEL_SCORES", "PER_BOX", "STRONG_SCORE", "candidate_statistics"]

LEVEL_SCORES = (0.1, 0.3, 0.5)  # per FPN level, the (location, class) pairs scoring at least these
STRONG_SCORE = 0.4  # the yolov4 preset's threshold: the boxes `dqi assess` keeps from a 0.05 run
LEVELS = 5  # P3-P7
# per final box, over its cluster (the box and the candidates it suppressed):
PER_BOX = ("suppressed",      # how many candidates it suppressed
           "score_mean",      # mean score of the cluster
           "score_std",       # their standard deviation
           "score_min",       # the lowest
           "iou_mean",        # mean IoU of the suppressed with the box (1 with none)
           "iou_min",         # the lowest (1 with none)
           "corner_spread",   # std of each corner over the cluster / sqrt(box area), mean of the 4
           "size_spread")     # std of log sqrt(area) over the cluster
AGGREGATES = ("mean", "min", "max")
GROUPS = ("all", "strong")  # every final box; those scoring >= STRONG_SCORE

CANDIDATE_STATISTICS: tuple[str, ...] = (
    "cand_n", "cand_n_final", "cand_n_strong", "cand_n_orphans", "cand_orphan_score_max", "cand_best_score",
    *(f"cand_p{level + 3}_max" for level in range(LEVELS)),
    *(f"cand_p{level + 3}_n_ge_{t:g}" for level in range(LEVELS) for t in LEVEL_SCORES),
    *(name for group in GROUPS for name in (
        f"cand_{group}_suppressed_sum",
        *(f"cand_{group}_{stat}_{how}" for stat in PER_BOX for how in AGGREGATES))),
)


@dataclass(frozen=True)
class Candidates:
    """One image's candidates before NMS, in the pixels of the image the final boxes are in.

    xyxy (N, 4) float32; scores (N,) in [0, 1]; classes (N,) int (the detector's class indices); levels (N,)
    int, the FPN level of each (0 = P3); level_max (LEVELS,) the best score of any location and class of
    each level, above the detector's threshold or not (0 where a level is missing); level_counts
    (LEVELS, len(LEVEL_SCORES)) how many (location, class) pairs of each level score >= LEVEL_SCORES.
    """

    xyxy: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    levels: np.ndarray
    level_max: np.ndarray
    level_counts: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.scores)
        if np.shape(self.xyxy) != (n, 4) or np.shape(self.classes) != (n,) or np.shape(self.levels) != (n,):
            raise DataError(f"candidates: xyxy {np.shape(self.xyxy)}, scores {np.shape(self.scores)}, classes "
                            f"{np.shape(self.classes)} and levels {np.shape(self.levels)} must describe one set of "
                            "N boxes: (N, 4), (N,), (N,), (N,)")
        if np.shape(self.level_max) != (LEVELS,) or np.shape(self.level_counts) != (LEVELS, len(LEVEL_SCORES)):
            raise DataError(f"candidates: level_max {np.shape(self.level_max)} and level_counts "
                            f"{np.shape(self.level_counts)} must be ({LEVELS},) and ({LEVELS}, {len(LEVEL_SCORES)})")
        if not (np.isfinite(self.xyxy).all() and np.isfinite(self.scores).all()):
            raise DataError("candidates: boxes and scores must be finite")


def candidate_statistics(candidates: Candidates, final: np.ndarray, *, nms_iou: float,
                         class_agnostic: bool) -> dict[str, float]:
    """The `CANDIDATE_STATISTICS` of one frame, name -> float.

    Args:
        candidates: every candidate the detector decoded before NMS.
        final: (K,) indices into the candidates of the boxes the detector returned.
        nms_iou: the NMS IoU threshold the detector ran with.
        class_agnostic: whether its NMS let boxes of any class suppress each other.

    Raises:
        DataError: an index of `final` outside the candidates or given twice.
    """
    from dqi.detectors.metrics import box_iou

    n = len(candidates.scores)
    final = np.asarray(final, np.int64).reshape(-1)
    if final.size and (final.min() < 0 or final.max() >= n or len(np.unique(final)) != len(final)):
        raise DataError(f"final boxes {final.tolist()} are not distinct indices of {n} candidates")
    xyxy = np.asarray(candidates.xyxy, np.float64)
    scores = np.asarray(candidates.scores, np.float64)
    classes = np.asarray(candidates.classes)
    values: dict[str, float] = {"cand_n": float(n), "cand_n_final": float(len(final))}
    strong = scores[final] >= STRONG_SCORE
    values["cand_n_strong"] = float(strong.sum())

    rest = np.setdiff1d(np.arange(n), final)
    overlap = box_iou(xyxy[final], xyxy[rest]) if len(final) and len(rest) else np.zeros((len(final), len(rest)))
    eligible = overlap > nms_iou
    if not class_agnostic:
        eligible &= classes[final][:, None] == classes[rest][None, :]
    # the suppressor in greedy NMS: the best-scoring final box that overlaps enough
    ranked = np.where(eligible, scores[final][:, None], -np.inf)
    owner = np.argmax(ranked, axis=0) if len(final) else np.zeros(len(rest), np.int64)
    orphan = ~eligible.any(axis=0) if len(final) else np.ones(len(rest), bool)
    values["cand_n_orphans"] = float(orphan.sum())
    values["cand_orphan_score_max"] = float(scores[rest][orphan].max()) if orphan.any() else 0.0
    level_max = np.asarray(candidates.level_max, np.float64)
    values["cand_best_score"] = float(level_max.max())
    for level in range(LEVELS):
        values[f"cand_p{level + 3}_max"] = float(level_max[level])
        for t, count in zip(LEVEL_SCORES, candidates.level_counts[level]):
            values[f"cand_p{level + 3}_n_ge_{t:g}"] = float(count)

    per_box = np.zeros((len(final), len(PER_BOX)))
    for k, box in enumerate(final):
        members = rest[(owner == k) & ~orphan]
        per_box[k] = _cluster(xyxy[box], scores[box], xyxy[members], scores[members],
                              overlap[k, (owner == k) & ~orphan])
    for group, chosen in (("all", np.ones(len(final), bool)), ("strong", strong)):
        rows = per_box[chosen]
        values[f"cand_{group}_suppressed_sum"] = float(rows[:, 0].sum())
        for column, stat in enumerate(PER_BOX):
            for how in AGGREGATES:
                values[f"cand_{group}_{stat}_{how}"] = float(getattr(np, how)(rows[:, column])) if len(rows) else 0.0
    return {name: values[name] for name in CANDIDATE_STATISTICS}


def _cluster(box: np.ndarray, score: float, members: np.ndarray, member_scores: np.ndarray,
             ious: np.ndarray) -> np.ndarray:
    """PER_BOX of one final box (4,) and score with its suppressed candidates (M, 4), (M,) and their IoUs (M,)."""
    cluster = np.vstack([box[None], members])
    cluster_scores = np.r_[score, member_scores]
    sides = np.maximum(cluster[:, 2:] - cluster[:, :2], 1e-6)  # (M + 1, 2) widths and heights
    scale = float(np.sqrt(sides[0, 0] * sides[0, 1]))
    return np.array([
        len(members),
        cluster_scores.mean(), cluster_scores.std(), cluster_scores.min(),
        ious.mean() if len(ious) else 1.0, ious.min() if len(ious) else 1.0,
        float(cluster.std(axis=0).mean()) / scale,
        float(np.log(np.sqrt(sides[:, 0] * sides[:, 1])).std()),
    ])
