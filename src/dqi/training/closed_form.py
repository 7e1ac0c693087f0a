"""`dqi train --model saliency|online-dqi|confidence|detection-summary`: closed-form predictors (least squares).

No network and no torch: the model is a line (or plane) of features a vehicle computes online
(`dqi.inference.features`), fitted on the train frames of the same three-way split as every other
model (`dqi.datasets.split_frames`), scored on all three. The run folder looks like a trained one:

    config.yaml   the TrainConfig (model, target, labels, detections, dataset, split)
    split.csv     frame ids and their part
    features.csv  the features of every labelled frame (frame_id, one column per feature)
    linear.json   the fitted model (`dqi.inference.linear.LinearPredictor`)
    metrics.csv   one row per part: n and R2, SRCC, PLCC, KRCC, RMSE against the target
    summary.json  last: the run is complete (val metrics as `best_val`, like a trained run's)

`dqi eval`, `dqi export`, `dqi predict` and `dqi monitor` take the folder; `dqi export` writes an
ONNX graph whose metadata name the features, so the torch-free runtime computes them itself.

The saliency term is taken from the label file's `saliency_term` column: `dqi label` computed it
exactly as the runtime does (the fine-grained map of the native frame), so fitting needs no image.
The detection features come from `config.detections` (the detector's output, a `dqi detect` file),
read against `config.dataset`; `object_term_all` also needs the image (the saliency of each box).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from dqi._util.files import write_atomic, write_csv
from dqi.errors import ConfigError, DataError
from dqi.inference.features import needs_detections
from dqi.inference.linear import CLOSED_FORM, LINEAR_FILE, LinearPredictor, fit
from dqi.metrics import METRIC_NAMES, evaluate
from dqi.quality.labels import check_varies, read_labels, target_values
from dqi.registry import get_predictor, list_predictors
from dqi.types import Boxes

__all__ = ["CLOSED_FORM", "parameter_count", "too_few_frames", "fit_closed_form", "frame_features",
           "evaluate_closed_form"]


def parameter_count(model: str) -> int:
    """The parameters of closed-form `model`'s least squares (a weight per feature and the intercept): the
    fewest train frames that fit it."""
    return len(CLOSED_FORM[model]) + 1


def too_few_frames(config, n_labelled: int, n_train: int) -> str:
    """What to say when `n_train` train frames (of `n_labelled`) cannot fit closed-form `config.model`: how many
    labelled frames it needs at the split's train share, and a smaller model to fit meanwhile."""
    needed = parameter_count(config.model)
    share = 1.0 - config.val_fraction - config.test_fraction
    labelled = math.ceil(needed / share)
    text = (f"{n_train} train frames (of {n_labelled} labelled, {share:.0%} train) cannot fit the "
            f"{needed} parameters of {config.model}: it needs at least {needed} train frames, about {labelled} "
            f"labelled frames (ten times that to fit well)")
    if config.model != "confidence":
        text += (f"; or fit --model confidence ({parameter_count('confidence')} parameters: the detector's mean "
                 "score), which needs the fewest frames")
    return text


def frame_features(labels: pd.DataFrame, names: tuple[str, ...], *, detections: str | None = None,
                   dataset: str | None = None, where: str = "") -> pd.DataFrame:
    """The named online features of every row of `labels`: a DataFrame (frame_id, *names), labels' order.

    Raises:
        ConfigError: a feature needs the detector's output and `detections` is None.
        DataError: a frame without detections in the file, or whose image cannot be read.
    """
    from dqi._util.images import read_bgr
    from dqi.inference.features import compute_features

    values = {"frame_id": labels["frame_id"].astype(str).tolist()}
    rest = list(names)
    if "saliency_term" in names and "saliency_term" in labels.columns:
        values["saliency_term"] = target_values(labels, "saliency_term", where).tolist()
        rest.remove("saliency_term")
    if rest:
        boxes = None
        if needs_detections(rest):
            if detections is None:
                raise ConfigError(f"features {', '.join(rest)} need the detector's output on the labelled frames: "
                                  "pass --detections FILE (and --dataset SPEC for a COCO results file)")
            boxes, matched = _read_detections(detections, dataset)
            if not set(values["frame_id"]) & matched:  # a file of other frames, or of none (`[]`)
                found = (f"e.g. frame {values['frame_id'][0]!r}, the file's {sorted(matched)[0]!r}" if matched
                         else "the file names no frame at all: an empty detections file")
                hint = "; a COCO results file is keyed by image ids: pass --dataset SPEC" if matched and not dataset \
                    else ""
                raise DataError(f"none of the {len(values['frame_id'])} labelled frames has an entry in these "
                                f"detections (0 matched; {found}){hint}", detections)
        rows = []
        for frame_id, image_path in zip(values["frame_id"], labels["image_path"].astype(str)):
            # a frame the detector found nothing in has no entry in a results file: no boxes
            frame_boxes = None if boxes is None else boxes.get(frame_id, Boxes.empty())
            image = read_bgr(image_path) if not set(rest) <= {"mean_score"} else None
            rows.append(compute_features(rest, image, frame_boxes))
        for index, name in enumerate(rest):
            values[name] = [float(row[index]) for row in rows]
    return pd.DataFrame({"frame_id": values["frame_id"], **{name: values[name] for name in names}})


def _read_detections(path: str, dataset: str | None) -> tuple[dict, set[str]]:
    """(frame_id -> Boxes, the frame ids the file has an entry for) of a detections file."""
    from dqi.datasets import open_dataset, read_detections

    opened = open_dataset(dataset) if dataset else None
    matched: set[str] = set()
    return read_detections(path, opened, matched=matched), matched


def _score(model: LinearPredictor, features: pd.DataFrame, targets: np.ndarray) -> dict[str, float]:
    return evaluate(model.predict(features[list(model.features)].to_numpy(np.float64)), targets)


def fit_closed_form(config) -> Path:
    """Fit `config.model` (a name of `CLOSED_FORM`) on the train frames; write the run folder (module docstring).

    A folder whose summary.json says the same settings is left as it is (the fit is deterministic).
    """
    from dqi.training.data import write_split

    if get_predictor(config.model).family != "closed-form":
        raise ConfigError(f"{config.model!r} is not a closed-form model ({', '.join(list_predictors('closed-form'))})")
    out = Path(config.out)
    summary_path = out / "summary.json"
    settings = config.to_dict()
    if summary_path.is_file():
        done = json.loads(summary_path.read_text(encoding="utf-8"))
        if {k: v for k, v in done.get("train_config", {}).items() if k not in ("resume", "out", "workers")} == \
                {k: v for k, v in settings.items() if k not in ("resume", "out", "workers")}:
            return out
    labels = read_labels(config.labels, required=("frame_id", "image_path"))
    targets = target_values(labels, config.target, config.labels)
    parts = config.split(labels["frame_id"].tolist())
    names = CLOSED_FORM[config.model]
    features = frame_features(labels, names, detections=config.detections, dataset=config.dataset,
                              where=config.labels)
    by_id = dict(zip(labels["frame_id"].astype(str), range(len(labels))))
    rows = {part: [by_id[frame_id] for frame_id in ids] for part, ids in zip(("train", "val", "test"), parts)}
    if len(rows["train"]) < parameter_count(config.model):
        raise DataError(too_few_frames(config, len(labels), len(rows["train"])), config.labels)
    check_varies(targets[rows["train"]], config.target, config.labels)
    train = features.iloc[rows["train"]][list(names)]
    if (train.nunique() <= 1).all():  # every feature the same on every train frame: the fit is a constant
        first = train.iloc[0]
        raise DataError(f"the features of {config.model} are the same on all {len(train)} train frames ("
                        + ", ".join(f"{name} = {first[name]:g}" for name in list(names)[:3])
                        + (", ..." if len(names) > 3 else "") + "): its fit would be a constant; "
                        + ("do the detections give these frames any boxes?" if needs_detections(names) else
                           "the frames do not differ in what it reads"), config.detections or config.labels)
    model = fit(config.model, features.iloc[rows["train"]][list(names)].to_numpy(np.float64),
                targets[rows["train"]], target=config.target)
    table = []
    for part, index in rows.items():
        if len(index) >= 2:
            metrics = _score(model, features.iloc[index], targets[index])
            table.append({"split": part, "n": len(index), **{name: metrics[name] for name in METRIC_NAMES}})
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "config.yaml", yaml.safe_dump(settings, sort_keys=False))
    write_split(out / "split.csv", *parts)
    write_csv(out / "features.csv", features, float_format="%.9g")
    write_atomic(out / LINEAR_FILE, json.dumps(model.to_dict(), indent=2) + "\n")
    write_csv(out / "metrics.csv", pd.DataFrame(table), float_format="%.6g")
    val = next((row for row in table if row["split"] == "val"), {})
    summary = {"model": config.model, "target": config.target, "features": list(names),
               "coef": list(model.coef), "intercept": model.intercept, "n_train": len(rows["train"]),
               "n_val": len(rows["val"]), "n_test": len(rows["test"]),
               "best_val": {name: val[name] for name in METRIC_NAMES} if val else {}, "train_config": settings}
    write_atomic(summary_path, json.dumps(summary, indent=2) + "\n")  # last: the run is complete
    return out


def evaluate_closed_form(run_dir: str | Path, labels: str | Path, *, split: str | None = None,
                         predictions: str | Path | None = None, detections: str | None = None,
                         dataset: str | None = None) -> dict:
    """`dqi eval` of a closed-form run: its model on the `split` frames (None: test) of `labels`.

    `detections`/`dataset` default to the run's own (config.yaml); give others for another label file.
    """
    from dqi.inference.linear import load_linear
    from dqi.training.data import read_split

    run_dir = Path(run_dir)
    model = load_linear(run_dir)
    config = yaml.safe_load((run_dir / "config.yaml").read_text(encoding="utf-8")) or {}
    table = read_labels(labels, required=("frame_id", "image_path"))
    if split != "all":
        parts = read_split(run_dir / "split.csv")
        split = split or "test"
        if not parts[split]:
            raise DataError(f"the run's split has no {split} frames", run_dir / "split.csv")
        wanted = set(parts[split])
        table = table[table["frame_id"].isin(wanted)].reset_index(drop=True)
        if len(table) != len(wanted):
            raise DataError(f"{len(wanted) - len(table)} {split} frames of the run are not in the label file", labels)
    features = frame_features(table, model.features, detections=detections or config.get("detections"),
                              dataset=dataset or config.get("dataset"), where=str(labels))
    targets = target_values(table, model.target, labels)
    pred = model.predict(features[list(model.features)].to_numpy(np.float64))
    if predictions is not None:
        write_csv(predictions, pd.DataFrame({"frame_id": table["frame_id"], model.target: targets, "pred": pred}))
    return {"run": str(run_dir), "checkpoint": LINEAR_FILE, "epoch": 0, "model": model.name, "preset": None,
            "parameters": len(model.coef) + 1, "split": split, "n": len(table), "labels": str(labels),
            "target": model.target, "metrics": evaluate(pred, targets)}
