"""How far can the detector's own output take a failure flag? A ceiling study on a `dqi assess` folder.

    dqi assess --out runs/selfassess --ceiling          # after the benchmark's run into the same folder

The benchmark asks whether the project's predictors flag the frames where the detector fails (F1 < 0.5);
the detector's mean confidence is the one to beat. This study asks how much better *any* predictor built
on the same online inputs could do: it fits off-the-shelf classifiers (scikit-learn's logistic regression
and gradient boosting) on the training frames of the benchmark's world, to the failing flag itself, from
growing sets of per-frame features:

- `mean_score`: the mean detection score (the `confidence` predictor, refitted as a classifier);
- `detections`: every feature of `dqi.inference.features.DETECTION_SUMMARY` (counts above score thresholds,
  score histogram, box-height histogram, counts per class), the mean and the sum of the scores;
- `detections+image`: those plus the exact saliency term S and five image statistics (mean and standard
  deviation of the gray frame, log variance of its Laplacian, the 5th percentile of its dark channel, the
  mean saturation): what a frame's look says of fog, darkness, noise and blur;
- `detections+true_count`: `detections` plus the frame's true object count from the ground truth: an
  upper bound for a predictor that counted the objects of a scene perfectly. It needs ground truth;
- `raw_*`: the same three sets with the detection features computed on the detector's output down to
  score 0.05 (`RunLayout.detections(SET, raw=True)`): the uncertain boxes the preset's threshold 0.4
  drops, which may say where objects were missed. Only when the run has the files.

Each row is scored on the benchmark's three test sets with `dqi.monitor.flagging.assess` (AUROC with its
95 % bootstrap interval, as results.csv). Features are cached in RUN/ceiling/features_SET.parquet; the
results go to RUN/ceiling/results.csv and results.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dqi.errors import DataError
from dqi.experiments.layout import SETS, RunLayout

__all__ = ["FAILING", "IMAGE_STATS", "classifiers", "feature_sets", "features", "image_stats", "missing_inputs",
           "study", "summary"]

IMAGE_STATS = ("gray_mean", "gray_std", "log_laplacian_var", "dark_p5", "saturation_mean")
FAILING = 0.5  # F1 below it: the benchmark's failing frame


def image_stats(image: np.ndarray) -> dict[str, float]:
    """The five `IMAGE_STATS` of a BGR uint8 frame."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return {"gray_mean": float(gray.mean()), "gray_std": float(gray.std()),
            "log_laplacian_var": float(np.log1p(cv2.Laplacian(gray, cv2.CV_32F).var())),
            "dark_p5": float(np.percentile(image.min(axis=2), 5)),
            "saturation_mean": float(cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[..., 1].mean())}


def summary(found, height: int) -> dict[str, float]:
    """`DETECTION_SUMMARY` of one frame's boxes, with the mean and the sum of their scores."""
    from dqi.inference.features import detection_summary

    scores = np.asarray(found.scores, np.float64)
    return {**detection_summary(found, height), "mean_score": float(scores.mean()) if len(scores) else 0.0,
            "sum_score": float(scores.sum())}


def features(run: Path, name: str) -> pd.DataFrame:
    """One row per labelled frame of a set: frame_id, f1, n_gt, saliency_term and every feature; cached."""
    from dqi._util.files import atomic_path
    from dqi._util.images import read_bgr
    from dqi.datasets import open_dataset, read_detections
    from dqi.quality.labels import read_labels
    from dqi.types import Boxes

    layout = RunLayout(run)
    cache, raw_file = layout.ceiling_features(name), layout.detections(name, raw=True)
    if cache.is_file():
        table = pd.read_parquet(cache)
        if "raw_mean_score" in table.columns or not raw_file.is_file():
            return table  # else a cache of before the raw files: built again with them
    labels = read_labels(layout.labels(name), required=("frame_id", "image_path", "f1", "n_gt", "saliency_term"))
    dataset = open_dataset(layout.spec(name))
    boxes = read_detections(layout.detections(name), dataset)
    raw = read_detections(raw_file, dataset) if raw_file.is_file() else None
    empty = Boxes.empty()
    rows = []
    for frame_id, path in zip(labels["frame_id"], labels["image_path"], strict=True):
        image = read_bgr(path)
        row = {**summary(boxes.get(frame_id, empty), image.shape[0]), **image_stats(image)}
        if raw is not None:
            row |= {f"raw_{key}": value for key, value in summary(raw.get(frame_id, empty), image.shape[0]).items()}
        rows.append(row)
    table = pd.concat([labels[["frame_id", "f1", "n_gt", "saliency_term"]].reset_index(drop=True),
                       pd.DataFrame(rows)], axis=1)
    with atomic_path(cache) as temp:
        table.to_parquet(temp, index=False)
    return table


def feature_sets(columns) -> dict[str, list[str]]:
    """The growing feature sets of the study, by name."""
    from dqi.inference.features import DETECTION_SUMMARY

    detections = [*DETECTION_SUMMARY, "mean_score", "sum_score"]
    missing = sorted(set(detections) - set(columns))
    if missing:
        raise DataError(f"ceiling: features missing from the cache: {missing}; delete RUN/ceiling to rebuild it")
    sets = {"mean_score": ["mean_score"], "detections": detections,
            "detections+image": [*detections, "saliency_term", *IMAGE_STATS],
            "detections+true_count": [*detections, "n_gt"]}
    raw = [f"raw_{name}" for name in detections]
    if set(raw) <= set(columns):
        sets |= {"raw_mean_score": ["raw_mean_score"], "raw_detections": raw,
                 "raw_detections+image": [*raw, "saliency_term", *IMAGE_STATS],
                 "raw_detections+true_count": [*raw, "n_gt"]}
    return sets


def classifiers(seed: int) -> dict:
    from sklearn.ensemble import HistGradientBoostingClassifier
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    return {"logistic": lambda: make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=5000)),
            "boosting": lambda: HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, max_leaf_nodes=15,
                                                               random_state=seed)}


def study(run: Path, *, resamples: int = 1000, seed: int = 0) -> pd.DataFrame:
    """RUN/ceiling/results.csv: one row per feature set, classifier and test set."""
    from dqi._util.files import write_atomic, write_csv
    from dqi.monitor.flagging import assess

    tables = {name: features(run, name) for name in SETS}
    train = tables["train"]
    failing = train["f1"].to_numpy() < FAILING
    if failing.all() or not failing.any():
        raise DataError(f"ceiling: the training frames are all {'failing' if failing.all() else 'passing'}: "
                        "no classifier to fit")
    rows = []
    for set_name, columns in feature_sets(train.columns).items():
        for model_name, make in classifiers(seed).items():
            model = make().fit(train[columns].to_numpy(np.float64), failing)
            for test in SETS[1:]:
                table = tables[test]
                f1 = table["f1"].to_numpy(np.float64)
                # higher = better frame, as every predictor of the benchmark: 1 - P(failing)
                score = 1.0 - model.predict_proba(table[columns].to_numpy(np.float64))[:, 1]
                row = assess(score, f1, f1, {"f1": f1 < FAILING}, resamples=resamples, seed=seed)
                rows.append({"features": set_name, "classifier": model_name, "test_set": test,
                             "needs_ground_truth": set_name.endswith("true_count"), **row})
            print(f"[ceiling] {set_name} / {model_name}: " + ", ".join(
                f"{r['test_set']} {r['auroc']:.3f}" for r in rows[-3:]), flush=True)
    result = pd.DataFrame(rows)
    csv, md = RunLayout(run).study_tables("ceiling")
    write_csv(csv, result, float_format="%.4f")
    lines = ["| features | classifier | test set | n | failing | AUROC [95% CI] | AUPRC | FPR@95%TPR | SRCC F1 |",
             "|---" * 9 + "|"]
    for r in result.itertuples():
        lines.append(f"| {r.features} | {r.classifier} | {r.test_set} | {int(r.n)} | {int(r.n_failing)} | "
                     f"{r.auroc:.3f} [{r.auroc_lo:.3f}, {r.auroc_hi:.3f}] | {r.auprc:.3f} | {r.fpr_at_95tpr:.3f} | "
                     f"{r.srcc_f1:.3f} |")
    write_atomic(md, "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def missing_inputs(run: Path) -> str | None:
    """What a self-assessment folder lacks for these studies (labels and preset detections of every set)."""
    layout = RunLayout(run)
    for name in SETS:
        for path in (layout.labels(name), layout.detections(name)):
            if not path.is_file():
                return f"{path} is missing: run `dqi assess --out {run}` first"
    return None

