"""Dataset-level average precision at one IoU (Pascal VOC all-point), for judging a detector.

Per-frame statistics live in `dqi.quality.index`; this is the whole-dataset number the default detector is
reported with. Ignore regions (KITTI DontCare) neither count as misses nor turn detections on them
into false positives.
"""

from __future__ import annotations

import time

import numpy as np

from dqi.types import Boxes, GroundTruth


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in a (N, 4) with every box in b (M, 4), xyxy pixels -> (N, M)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def _intersection_over_det(det: np.ndarray, regions: np.ndarray) -> np.ndarray:
    lt = np.maximum(det[:, None, :2], regions[None, :, :2])
    rb = np.minimum(det[:, None, 2:], regions[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = np.prod(np.clip(det[:, 2:] - det[:, :2], 0, None), axis=1)
    return inter / np.maximum(area[:, None], 1e-12)


def average_precision(detections: list[Boxes], truths: list[GroundTruth], *, iou: float = 0.5,
                      label: str | None = None, min_height: float = 0.0) -> tuple[float, int]:
    """AP of one class (or of all classes as one when `label` is None) over a dataset.

    Args:
        detections, truths: one entry per image, in the same order.
        label: the class to score; None scores class-agnostically.
        min_height: ground-truth boxes lower than this (pixels) are treated as ignore regions,
            and so are detections lower than it, as KITTI does for its difficulty levels.
    Returns:
        (AP in [0, 1], number of ground-truth objects counted); AP is NaN when there are none.
    """
    records = []  # (score, is_tp) of every counted detection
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
        ious = box_iou(det_boxes, gt) if len(gt) else np.zeros((len(det_boxes), 0))
        covered = (_intersection_over_det(det_boxes, truth.xyxy[neutral].astype(np.float64))
                   if neutral.any() else np.zeros((len(det_boxes), 0)))
        det_heights = det_boxes[:, 3] - det_boxes[:, 1]
        for i in range(len(det_boxes)):
            candidates = np.where(~taken, ious[i], -1.0) if len(gt) else np.zeros(0)
            best = int(np.argmax(candidates)) if len(candidates) else -1
            if best >= 0 and candidates[best] >= iou:
                taken[best] = True
                records.append((float(det_scores[i]), True))
            elif (covered.shape[1] and covered[i].max() >= 0.5) or (min_height > 0 and det_heights[i] < min_height):
                continue
            else:
                records.append((float(det_scores[i]), False))
    if n_truth == 0:
        return float("nan"), 0
    if not records:
        return 0.0, n_truth
    records.sort(key=lambda r: -r[0])
    tp = np.cumsum([r[1] for r in records], dtype=np.float64)
    fp = np.cumsum([not r[1] for r in records], dtype=np.float64)
    recall = tp / n_truth
    precision = tp / np.maximum(tp + fp, 1e-12)
    # VOC 2010+ all-point interpolation: area under the monotone precision envelope.
    recall = np.concatenate([[0.0], recall, [1.0]])
    precision = np.concatenate([[0.0], precision, [0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.where(recall[1:] != recall[:-1])[0]
    return float(np.sum((recall[steps + 1] - recall[steps]) * precision[steps + 1])), n_truth


def mean_average_precision(detections: list[Boxes], truths: list[GroundTruth], *, iou: float = 0.5,
                           min_height: float = 0.0) -> dict[str, float]:
    """Class-agnostic AP (key "agnostic"), the AP of each class with ground truth, and their mean ("mAP")."""
    result = {"agnostic": average_precision(detections, truths, iou=iou, min_height=min_height)[0]}
    classes = sorted({label for truth in truths for label, ig in zip(truth.labels, truth.ignore) if not ig})
    per_class = {}
    for label in classes:
        ap, n = average_precision(detections, truths, iou=iou, label=label, min_height=min_height)
        if n:
            per_class[label] = ap
    result.update(per_class)
    result["mAP"] = float(np.mean(list(per_class.values()))) if per_class else float("nan")
    return result


# --- the default detector under bad conditions (README results table) ---------------------------

def _local_fog(rgb: np.ndarray, c: float, rng: np.random.Generator) -> np.ndarray:
    import cv2

    haze = cv2.GaussianBlur(rgb, (0, 0), 1.0 + 2.0 * c).astype(np.float32)
    alpha = 0.75 * c
    return np.clip(haze * (1 - alpha) + 235.0 * alpha, 0, 255).astype(np.uint8)


def _local_darken(rgb: np.ndarray, c: float, rng: np.random.Generator) -> np.ndarray:
    import cv2

    hls = cv2.cvtColor(rgb, cv2.COLOR_RGB2HLS).astype(np.float32)
    hls[:, :, 1] *= 1.0 - c
    return cv2.cvtColor(np.clip(hls, 0, 255).astype(np.uint8), cv2.COLOR_HLS2RGB)


def _gaussian_blur(rgb: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(rgb, (0, 0), sigma)


def conditions() -> tuple[list[tuple[str, float, object]], str]:
    """(name, level, function(rgb, level, rng) -> rgb) of every evaluated condition, and their source."""
    try:
        from dqi.studies import artifacts
    except ImportError:
        artifacts = None
    if artifacts is not None and all(hasattr(artifacts, n) for n in ("fog", "darken", "speed")):
        fog = lambda rgb, c, rng: artifacts.fog(rgb, c, seed=int(rng.integers(2**31)))  # noqa: E731
        dark = lambda rgb, c, rng: artifacts.darken(rgb, c, seed=int(rng.integers(2**31)))  # noqa: E731
        speed = lambda rgb, c, rng: artifacts.speed(rgb, c, seed=int(rng.integers(2**31)))  # noqa: E731
        source = "dqi.studies.artifacts"
    else:
        fog, dark, speed, source = _local_fog, _local_darken, None, "local"
    table = [("clean", 0.0, None), ("fog", 0.3, fog), ("fog", 0.6, fog), ("dark", 0.5, dark), ("dark", 0.8, dark),
             ("gaussian-blur", 2.0, _gaussian_blur), ("gaussian-blur", 4.0, _gaussian_blur)]
    if speed is not None:
        table.append(("speed", 1.0, speed))
    return table, source


def evaluate_conditions(model_path, folder, *, n: int, seed: int, size: tuple[int, int],
                        threads: int = 2, batch: int = 4) -> dict:
    """mAP@0.5 of a default-detector checkpoint on `n` fresh scenes of `seed`, clean and degraded.

    `threads`: torch's threads while evaluating (restored afterwards).
    """
    from dqi._util.parallel import torch_threads

    with torch_threads(threads):
        return _evaluate_conditions(model_path, folder, n=n, seed=seed, size=size, batch=batch)


def _evaluate_conditions(model_path, folder, *, n: int, seed: int, size: tuple[int, int], batch: int) -> dict:
    import cv2
    from tqdm import tqdm

    from dqi.detectors.scenes import generate_scenes, load_scenes
    from dqi.detectors.torchvision_backend import DefaultDetector

    images, truths = load_scenes(generate_scenes(folder, n, seed, size))
    detector = DefaultDetector(model_path, score_threshold=0.05)
    table, source = conditions()
    results = {"scenes": n, "seed": seed, "size": list(size), "artifact_source": source,
               "score_threshold": 0.05, "rows": []}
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
               "all": mean_average_precision(detections, truths),
               "height>=25px": mean_average_precision(detections, truths, min_height=25.0)}
        results["rows"].append(row)
    return results


def format_table(results: dict) -> str:
    """Markdown table of `evaluate_conditions` results."""
    classes = sorted({k for row in results["rows"] for k in row["all"] if k not in ("agnostic", "mAP")})
    head = ["condition", "agnostic AP", "mAP", *classes, "agnostic AP (h>=25px)", "mAP (h>=25px)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in results["rows"]:
        label = row["condition"] if row["condition"] == "clean" else f"{row['condition']} {row['level']:g}"
        a, b = row["all"], row["height>=25px"]
        cells = [label, a["agnostic"], a["mAP"], *(a.get(c, float("nan")) for c in classes), b["agnostic"], b["mAP"]]
        lines.append("| " + " | ".join(c if isinstance(c, str) else f"{c:.3f}" for c in cells) + " |")
    return "\n".join(lines)
