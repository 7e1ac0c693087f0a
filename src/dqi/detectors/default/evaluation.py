"""Dataset-level AP at one IoU, Pascal VOC all-point (`dqi.detectors.metrics.ap_voc_all_point`), for judging a detector.

Per-frame statistics (COCO's 101-point AP) live in `dqi.detectors.metrics`; this is the whole-dataset
number the default detector is reported with, and every table here names its rule ("VOC all-point").
Ignore regions (KITTI DontCare) neither count as misses nor turn detections on them into false
positives; `min_height` applies KITTI's height cut alone (not its occlusion and truncation levels).
"""

from __future__ import annotations

import time

import numpy as np

from dqi.detectors.metrics import ap_voc_all_point, box_ioa, box_iou
from dqi.types import Boxes, GroundTruth

AP_RULE = "VOC all-point"


def voc_ap(detections: list[Boxes], truths: list[GroundTruth], *, iou: float = 0.5,
           label: str | None = None, min_height: float = 0.0) -> tuple[float, int]:
    """VOC all-point AP of one class (or of all classes as one when `label` is None) over a dataset.

    Args:
        detections, truths: one entry per image, in the same order.
        label: the class to score; None scores class-agnostically.
        min_height: ground-truth boxes lower than this (pixels) are treated as ignore regions,
            and so are detections lower than it, as KITTI does for its difficulty levels.
    Returns:
        (AP in [0, 1], number of ground-truth objects counted); AP is NaN when there are none.
    """
    scores, hits = [], []  # of every counted detection
    n_truth = 0
    for det, truth in zip(detections, truths):
        keep_det = np.ones(len(det), bool) if label is None else np.array([x == label for x in det.labels], bool)
        det_boxes = det.xyxy[keep_det].astype(np.float64)
        det_scores = det.scores[keep_det]
        is_class = (np.ones(len(truth), bool) if label is None
                    else np.array([x == label for x in truth.labels], bool))
        heights = truth.xyxy[:, 3] - truth.xyxy[:, 1]
        counted = is_class & ~truth.ignore & (heights >= min_height)
        # Other-class truths never make a detection of `label` a false positive only when they are
        # ignore regions; a detection on a small (below min_height) object of the class is neutral.
        neutral = truth.ignore | (is_class & (heights < min_height))
        gt = truth.xyxy[counted].astype(np.float64)
        n_truth += len(gt)
        order = np.argsort(-det_scores, kind="stable")
        det_boxes, det_scores = det_boxes[order], det_scores[order]
        taken = np.zeros(len(gt), bool)
        ious = box_iou(det_boxes, gt)
        covered = box_ioa(det_boxes, truth.xyxy[neutral])
        det_heights = det_boxes[:, 3] - det_boxes[:, 1]
        for i in range(len(det_boxes)):
            candidates = np.where(~taken, ious[i], -1.0)
            best = int(np.argmax(candidates)) if len(candidates) else -1
            if best >= 0 and candidates[best] >= iou:
                taken[best] = True
                scores.append(float(det_scores[i]))
                hits.append(True)
            elif (covered.shape[1] and covered[i].max() >= 0.5) or (min_height > 0 and det_heights[i] < min_height):
                continue
            else:
                scores.append(float(det_scores[i]))
                hits.append(False)
    return ap_voc_all_point(scores, hits, n_truth), n_truth


def voc_map(detections: list[Boxes], truths: list[GroundTruth], *, iou: float = 0.5,
            min_height: float = 0.0) -> dict[str, float]:
    """VOC all-point APs: class-agnostic (key "agnostic"), of each class with ground truth, and their mean ("mAP")."""
    result = {"agnostic": voc_ap(detections, truths, iou=iou, min_height=min_height)[0]}
    classes = sorted({label for truth in truths for label, ig in zip(truth.labels, truth.ignore) if not ig})
    per_class = {}
    for label in classes:
        ap, n = voc_ap(detections, truths, iou=iou, label=label, min_height=min_height)
        if n:
            per_class[label] = ap
    result.update(per_class)
    result["mAP"] = float(np.mean(list(per_class.values()))) if per_class else float("nan")
    return result


# --- the default detector under bad conditions (README results table) ---------------------------

def _gaussian_blur(rgb: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(rgb, (0, 0), sigma)


def _artifact(name: str):
    """`dqi.synth.artifacts`' `name` as function(rgb, level, rng) -> rgb, its seed drawn from `rng`."""
    from dqi.synth.artifacts import apply_artifact

    return lambda rgb, c, rng: apply_artifact(name, rgb, c, seed=int(rng.integers(2**31)))


def conditions() -> tuple[list[tuple[str, float, object]], str]:
    """(name, level, function(rgb, level, rng) -> rgb) of every evaluated condition, and their source."""
    fog, dark, speed = _artifact("fog"), _artifact("darken"), _artifact("speed")
    table = [("clean", 0.0, None), ("fog", 0.3, fog), ("fog", 0.6, fog), ("dark", 0.5, dark), ("dark", 0.8, dark),
             ("gaussian-blur", 2.0, _gaussian_blur), ("gaussian-blur", 4.0, _gaussian_blur), ("speed", 1.0, speed)]
    return table, "dqi.synth.artifacts"


def evaluate_conditions(model_path, folder, *, n: int, seed: int, size: tuple[int, int],
                        threads: int = 2, batch: int = 4) -> dict:
    """VOC all-point AP@0.5 of a default-detector checkpoint on `n` fresh scenes of `seed`, clean and degraded.

    `threads`: torch's threads while evaluating (restored afterwards).
    """
    from dqi._util.parallel import torch_threads

    with torch_threads(threads):
        return _evaluate_conditions(model_path, folder, n=n, seed=seed, size=size, batch=batch)


def _evaluate_conditions(model_path, folder, *, n: int, seed: int, size: tuple[int, int], batch: int) -> dict:
    import cv2
    from tqdm import tqdm

    from dqi.detectors.default.scenes import generate_scenes, load_scenes
    from dqi.detectors.torchvision_backend import DefaultDetector

    images, truths = load_scenes(generate_scenes(folder, n, seed, size))
    detector = DefaultDetector(model_path, score_threshold=0.05)
    table, source = conditions()
    results = {"scenes": n, "seed": seed, "size": list(size), "artifact_source": source,
               "score_threshold": 0.05, "ap_rule": AP_RULE, "iou": 0.5, "rows": []}
    for name, level, function in tqdm(table, desc="evaluate", unit="condition"):
        rng = np.random.default_rng([seed, 3])
        degraded = images if function is None else [
            cv2.cvtColor(function(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), level, rng), cv2.COLOR_RGB2BGR)
            for img in images]
        started = time.perf_counter()
        detections = []
        for start in range(0, len(degraded), batch):
            detections.extend(detector.detect(degraded[start:start + batch]))
        seconds = time.perf_counter() - started
        row = {"condition": name, "level": level, "ms_per_image": 1000 * seconds / len(degraded),
               "all": voc_map(detections, truths),
               "height>=25px": voc_map(detections, truths, min_height=25.0)}
        results["rows"].append(row)
    return results


def format_table(results: dict) -> str:
    """Markdown table of `evaluate_conditions` results; the headers name the AP rule (VOC all-point, IoU 0.5)."""
    classes = sorted({k for row in results["rows"] for k in row["all"] if k not in ("agnostic", "mAP")})
    head = ["condition", "agnostic AP50 (VOC)", "mAP50 (VOC)", *(f"{c} AP50" for c in classes),
            "agnostic AP50 (VOC, h>=25px)", "mAP50 (VOC, h>=25px)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in results["rows"]:
        label = row["condition"] if row["condition"] == "clean" else f"{row['condition']} {row['level']:g}"
        a, b = row["all"], row["height>=25px"]
        cells = [label, a["agnostic"], a["mAP"], *(a.get(c, float("nan")) for c in classes), b["agnostic"], b["mAP"]]
        lines.append("| " + " | ".join(c if isinstance(c, str) else f"{c:.3f}" for c in cells) + " |")
    return "\n".join(lines)
