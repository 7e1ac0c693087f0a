"""`dqi train --model hybrid`: the line and the head features of `dqi.models.hybrid`, from a label file.

The exact saliency term S of every frame is the label file's `saliency_term` column (`dqi label`
computed it as the runtime does: the fine-grained map of the native frame). With
`--inputs image+detections` the detector's output (`--detections FILE`, a `dqi detect` output read
against `--dataset`) adds to the line the object term over every detection, O_all (the closed-form
`online-dqi`'s second value), the mean score and the detection summary
(`dqi.inference.features.DETECTION_SUMMARY`), and the summary to the fusion head. The line is fitted
by least squares on the train frames (the minimum-norm solution where summary counts are collinear, or
frames fewer than values);
the head features are standardised with their mean and standard deviation there.

    overrides, inputs = fit_hybrid(config, labels, train_ids, train_targets)
    model = create_model("hybrid", preset=config.preset, **overrides)
    dataset = DQIDataset(labels, model.config.preprocess, ids, extras=inputs)
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd

from dqi.errors import ConfigError, DataError
from dqi.inference.features import DETECTION_SUMMARY
from dqi.inference.linear import least_squares

__all__ = ["INPUTS", "line_features", "head_features", "hybrid_inputs", "fit_hybrid"]

INPUTS = ("image", "image+detections")


def line_features(inputs: str) -> tuple[str, ...]:
    """The values of the hybrid's line: S; with the detector's output O_all, the mean score and the summary too."""
    if inputs not in INPUTS:
        raise ConfigError(f"--inputs must be one of {', '.join(INPUTS)}, got {inputs!r}")
    if inputs == "image":
        return ("saliency_term",)
    return ("saliency_term", "object_term_all", "mean_score", *DETECTION_SUMMARY)


def head_features(inputs: str, saliency: str) -> tuple[str, ...]:
    """Names of the values the hybrid's fusion head takes, for `--inputs` and the saliency way."""
    if saliency == "input":
        return line_features(inputs)
    return DETECTION_SUMMARY if inputs == "image+detections" else ()


def hybrid_inputs(model_config, labels: pd.DataFrame, *, detections: str | None = None, dataset: str | None = None,
                  where: str = "") -> dict[str, np.ndarray]:
    """The hybrid's inputs besides the image, row for row of `labels`.

    Args:
        model_config: a `HybridConfig`, or anything with its `line_features`, `head_features` and `saliency`.

    Returns:
        {"features": (N, F) float64} when there are head features, and {"line": (N, L) float64} in the
        "residual" way (`dqi.models.hybrid`).

    Raises:
        DataError: the labels lack `saliency_term` (labels of an older `dqi label`), or a frame's detections
            cannot be read. ConfigError: detection features without `detections`.
    """
    from dqi.training.closed_form import frame_features

    if "saliency_term" not in labels.columns:
        raise DataError("the hybrid needs the labels' saliency_term column (label the dataset again with dqi "
                        "label)", where)
    residual = model_config.saliency == "residual"
    names = tuple(dict.fromkeys((*(model_config.line_features if residual else ()), *model_config.head_features)))
    if any(name != "saliency_term" for name in names) and detections is None:
        raise ConfigError("--inputs image+detections needs the detector's output on the labelled frames: "
                          "pass --detections FILE (and --dataset SPEC for a COCO results file)")
    table = frame_features(labels, names, detections=detections, dataset=dataset, where=where)
    out = {}
    if model_config.head_features:
        out["features"] = table[list(model_config.head_features)].to_numpy(np.float64)
    if residual:
        out["line"] = table[list(model_config.line_features)].to_numpy(np.float64)
    return out


def fit_hybrid(config, labels: pd.DataFrame, train_ids, train_targets: np.ndarray
               ) -> tuple[dict, dict[str, np.ndarray]]:
    """The `create_model("hybrid", ...)` overrides fitted on the train frames, and the inputs of every row.

    Args:
        config: the TrainConfig (`base`, `saliency`, `inputs`, `detections`, `dataset`, `labels`).
        labels: the whole label table; `train_ids` its train frames; `train_targets` their targets.
    """
    line, head = line_features(config.inputs), head_features(config.inputs, config.saliency)
    # the line's values always, to fit it (in the "input" way they are head features too)
    names = SimpleNamespace(line_features=line, head_features=head, saliency="residual")
    inputs = hybrid_inputs(names, labels, detections=config.detections, dataset=config.dataset, where=config.labels)
    rows = pd.Index(labels["frame_id"].astype(str)).get_indexer([str(i) for i in train_ids])
    targets = np.asarray(train_targets, np.float64)
    values = inputs["line"][rows].astype(np.float64)
    if len(rows) < 2:
        raise DataError(f"{len(rows)} train frame cannot fit a line", config.labels)
    coef, intercept = least_squares(values, targets)
    residual = targets - (values @ np.asarray(coef) + intercept)
    std = float(targets.std())
    overrides = {"base": config.base, "saliency": config.saliency, "line_features": line, "head_features": head,
                 "coef": coef, "intercept": intercept,
                 "target_mean": float(targets.mean()), "target_std": std if std > 1e-6 else 1.0,
                 "residual_std": max(float(residual.std()), 1e-3)}
    if head:
        train = inputs["features"][rows].astype(np.float64)
        spread = train.std(axis=0)
        overrides["feature_mean"] = tuple(float(v) for v in train.mean(axis=0))
        overrides["feature_std"] = tuple(float(v) if v > 1e-6 else 1.0 for v in spread)  # constant: left as it is
    if config.saliency != "residual":
        inputs.pop("line")
    return overrides, inputs
