"""Dataset-level AP@0.5 scored by pycocotools (the reference implementation), with KITTI's ignore rule.

The tables that judge a detector (benchmarks/detector_targets.py, the default detector's drift test) use
this; the per-frame DQI keeps the project's own AP (`dqi.detectors.metrics`). pycocotools is in the dev
extra (`pip install 'dqi[dev]'`) and imported only here.

How KITTI's rule is put into COCO terms:
- DontCare regions (`GroundTruth.ignore`) become crowd boxes (`iscrowd=1`) of every category: a detection
  lying on one (intersection over the detection's area >= the IoU threshold) is neither TP nor FP.
- With `min_height`, objects lower than it are left out the way COCO leaves out objects outside an area
  range (their `area` is set outside the one range, so COCOeval marks them `_ignore`: found or missed,
  they do not count; COCOeval overwrites a plain `ignore` field with `iscrowd`, so that field cannot be
  used), and detections lower than it are dropped before scoring (KITTI's devkit skips them).
One area range (everything) and up to 100 detections per image; AP is COCO's 101-point interpolation.
"""

from __future__ import annotations

import contextlib
import io

import numpy as np

from dqi.types import Boxes, GroundTruth

AP_RULE = "pycocotools COCOeval, 101-point, IoU 0.5"
AGNOSTIC = "object"  # the one category of class-agnostic scoring


def _coco_inputs(detections: list[Boxes], truths: list[GroundTruth], categories: list[str],
                 class_aware: bool, min_height: float) -> tuple[dict, list[dict]]:
    ids = {name: i + 1 for i, name in enumerate(categories)}
    images, annotations, results = [], [], []

    def xywh(box) -> list[float]:
        x1, y1, x2, y2 = (float(v) for v in box)
        return [x1, y1, x2 - x1, y2 - y1]

    for image_id, (det, truth) in enumerate(zip(detections, truths), start=1):
        images.append({"id": image_id})
        for box, label, ignore in zip(truth.xyxy, truth.labels, truth.ignore):
            x, y, w, h = xywh(box)
            if ignore:  # a DontCare region: a crowd box in every category
                for category in ids.values():
                    annotations.append({"image_id": image_id, "category_id": category, "bbox": [x, y, w, h],
                                        "area": w * h, "iscrowd": 1})
                continue
            if class_aware and label not in ids:
                continue
            annotations.append({"image_id": image_id, "category_id": ids[label if class_aware else AGNOSTIC],
                                "bbox": [x, y, w, h], "area": w * h if h >= min_height else -1.0, "iscrowd": 0})
        for box, score, label in zip(det.xyxy, det.scores, det.labels):
            x, y, w, h = xywh(box)
            if h < min_height or (class_aware and label not in ids):
                continue
            results.append({"image_id": image_id, "category_id": ids[label if class_aware else AGNOSTIC],
                            "bbox": [x, y, w, h], "score": float(score)})
    for number, annotation in enumerate(annotations, start=1):
        annotation["id"] = number
    dataset = {"images": images, "annotations": annotations,
               "categories": [{"id": i, "name": name} for name, i in ids.items()]}
    return dataset, results


def coco_ap50(detections: list[Boxes], truths: list[GroundTruth], *, class_aware: bool = False,
              min_height: float = 0.0, iou: float = 0.5) -> dict[str, float]:
    """AP at one IoU by pycocotools over a whole dataset.

    Args:
        detections, truths: one entry per image, in the same order (pixels xyxy).
        class_aware: score each class of the ground truth apart; else every box is one class.
        min_height: KITTI's height cut in pixels (25 for its moderate level); 0 counts every object.
    Returns:
        Class-agnostic: {"AP": value}. Class-aware: {"mAP": mean over classes with counted objects,
        CLASS: AP of each of them}. NaN where nothing counts.
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if class_aware:
        categories = sorted({label for t in truths for label, ig in zip(t.labels, t.ignore) if not ig})
    else:
        categories = [AGNOSTIC]
    dataset, results = _coco_inputs(detections, truths, categories, class_aware, min_height)
    counted = {categories[a["category_id"] - 1] for a in dataset["annotations"] if not a["iscrowd"] and a["area"] >= 0}
    if not counted:
        return {"mAP": float("nan")} if class_aware else {"AP": float("nan")}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        truth = COCO()
        truth.dataset = dataset
        truth.createIndex()
        predicted = truth.loadRes(results) if results else None
        if predicted is None:
            per_class = {name: 0.0 for name in categories if name in counted}
        else:
            evaluator = COCOeval(truth, predicted, iouType="bbox")
            evaluator.params.iouThrs = np.array([iou])
            evaluator.params.areaRng = [[0.0, 1e10]]
            evaluator.params.areaRngLbl = ["all"]
            evaluator.params.maxDets = [100]
            evaluator.evaluate()
            evaluator.accumulate()
            precision = evaluator.eval["precision"][0, :, :, 0, 0]  # (recall thresholds, categories)
            per_class = {}
            for k, name in enumerate(categories):
                column = precision[:, k]
                if (column > -1).any():  # -1: the category has no counted object
                    per_class[name] = float(np.mean(column[column > -1]))
    if not class_aware:
        return {"AP": per_class.get(AGNOSTIC, float("nan"))}
    return {"mAP": float(np.mean(list(per_class.values()))) if per_class else float("nan"), **per_class}


# The drift test of the default detector (tests/detectors/test_default_detector.py) and its benchmark
# (benchmarks/detector_drift.py): AP@0.5 on objects >= 25 px of the first DRIFT_SCENES scenes of DRIFT_SEED
# at each of DRIFT_SIZES must reach DRIFT_BAR.
DRIFT_SEED = 4242
DRIFT_SCENES = 8
DRIFT_SIZES = ((621, 188), (1242, 375))
DRIFT_BAR = 0.8


def drift_ap(detector, folder, size: tuple[int, int], n: int = DRIFT_SCENES) -> tuple[float, float]:
    """Class-agnostic AP@0.5 on objects >= 25 px of `detector` on scenes of seed DRIFT_SEED at `size`.

    The `n` (>= DRIFT_SCENES) scenes are rendered into `folder` (kept there for a rerun); each image is
    detected alone. Returns (AP on the first DRIFT_SCENES, the drift test's number; AP on all `n`).
    """
    from dqi.detectors.default.scenes import generate_scenes, load_scenes

    if n < DRIFT_SCENES:
        raise ValueError(f"n must be >= {DRIFT_SCENES}, got {n}")
    images, truths = load_scenes(generate_scenes(folder, n, DRIFT_SEED, size))
    detections = [detector.detect([image])[0] for image in images]
    first = coco_ap50(detections[:DRIFT_SCENES], truths[:DRIFT_SCENES], min_height=25.0)["AP"]
    return first, coco_ap50(detections, truths, min_height=25.0)["AP"]
